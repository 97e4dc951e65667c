"""Trained reach policies outside training: ONNX export with metadata, and the torch-free runtime.

``dhlearn.policy.export`` needs torch and SB3 (imported inside its functions);
``dhlearn.policy.runtime`` and ``dhlearn.policy.metadata`` need only NumPy and ONNX Runtime, so the
deployment host never loads torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dhlearn._lazy import lazy_getattr

__all__ = ["export_policy", "PolicyRuntime", "PolicyStep", "PolicyMetadata", "PolicyError", "load_metadata"]

_LAZY = {
    "export_policy": "dhlearn.policy.export",
    "PolicyRuntime": "dhlearn.policy.runtime",
    "PolicyStep": "dhlearn.policy.runtime",
    "PolicyError": "dhlearn.policy.metadata",
    "PolicyMetadata": "dhlearn.policy.metadata",
    "load_metadata": "dhlearn.policy.metadata",
}

if TYPE_CHECKING:  # pragma: no cover
    from dhlearn.policy.export import export_policy
    from dhlearn.policy.metadata import PolicyError, PolicyMetadata, load_metadata
    from dhlearn.policy.runtime import PolicyRuntime, PolicyStep


__getattr__ = lazy_getattr(__name__, _LAZY)
