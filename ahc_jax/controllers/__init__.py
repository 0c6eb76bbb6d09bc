"""Control laws behind one interface (see :mod:`ahc_jax.controllers.base`)."""

from .base import Controller as Controller
from .base import Measurement as Measurement
from .basic import PD as PD
from .basic import Feedforward as Feedforward
from .basic import NoControl as NoControl
from .basic import OpenLoop as OpenLoop
from .fir import FIRFeedforward as FIRFeedforward
from .model_based import NGPC as NGPC
from .model_based import SMC as SMC
from .model_based import SMCNGPC as SMCNGPC
from .model_based import FeedbackLinearisingPD as FeedbackLinearisingPD

REGISTRY: dict[str, type[Controller]] = {
    c.name: c
    for c in (
        NoControl,
        OpenLoop,
        PD,
        Feedforward,
        FIRFeedforward,
        FeedbackLinearisingPD,
        SMC,
        NGPC,
        SMCNGPC,
    )
}
