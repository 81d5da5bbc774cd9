"""Real-time decoding: a trained model fed raw chunks, the newest window's scores after each.

:class:`StreamingDecoder` (:mod:`.decoder`) chains the causal preprocessing
(:mod:`.preprocessor`) and a trunk compiled for streaming (:mod:`.compiler`, on the
ring buffers of :mod:`.ring`) that computes only the positions each step adds;
:func:`replay` (:mod:`.replay`) streams recorded segments through it at real time
and reports the step latency and the decisions. With a fitted quality monitor
(``quality=``) the decoder runs it on the raw stream (:mod:`.quality_stream`, flags equal
to the offline ``score``'s) and masks the electrodes it flags; :mod:`.fault_replay`
replays recordings with a fault injected mid-stream (the ``stream --fault`` command).
"""

from .compiler import ELEMENTWISE_MODULES
from .decoder import MITIGATIONS, StreamingDecoder
from .quality_stream import QualityEvent, StreamingQuality
from .replay import ReplayReport, replay

__all__ = ["StreamingDecoder", "ELEMENTWISE_MODULES", "MITIGATIONS", "QualityEvent", "ReplayReport", "StreamingQuality",
           "replay"]
