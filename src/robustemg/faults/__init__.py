"""When contacts really fail: fault models injected into raw signals, the channel-quality
monitor, mitigation (drop or interpolate) and the fault protocol.

Modules: ``augment`` (training on faults), ``injection``, ``mitigation``, ``protocol``, ``quality``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

from ..core.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    "FAULT_TYPES": "robustemg.faults.injection",
    "CONTACT_FAULTS": "robustemg.faults.injection",
    "FAULT_MODELS": "robustemg.faults.injection",
    "FaultContext": "robustemg.faults.injection",
    "FaultModel": "robustemg.faults.injection",
    "register_fault": "robustemg.faults.injection",
    "fault_types": "robustemg.faults.injection",
    "contact_faults": "robustemg.faults.injection",
    "FaultRanges": "robustemg.faults.injection",
    "FaultedSignal": "robustemg.faults.injection",
    "affected_channels": "robustemg.faults.injection",
    "check_fault_type": "robustemg.faults.injection",
    "inject_fault": "robustemg.faults.injection",
    "FAULT_AUGMENT_DEFAULTS": "robustemg.faults.augment",
    "FaultAugmentSettings": "robustemg.faults.augment",
    "build_fault_pool": "robustemg.faults.augment",
    "resolve_fault_settings": "robustemg.faults.augment",
    "HANDLINGS": "robustemg.faults.mitigation",
    "MITIGATIONS": "robustemg.faults.mitigation",
    "mitigate": "robustemg.faults.mitigation",
    "FaultResult": "robustemg.faults.protocol",
    "evaluate_faults": "robustemg.faults.protocol",
    "fault_metric_name": "robustemg.faults.protocol",
    "DEFAULT_FAULT_RATES": "robustemg.faults.protocol",
    "CRITERIA": "robustemg.faults.quality",
    "QualityThresholds": "robustemg.faults.quality",
    "QualityReport": "robustemg.faults.quality",
    "QualityMonitor": "robustemg.faults.quality",
    "find_mains": "robustemg.faults.quality",
    "live_neighbour_mean": "robustemg.faults.quality",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
