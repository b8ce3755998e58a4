"""Ground-truth poses on zenoh, as the simulator publishes and reads them.

The type and key are `companion.truth`'s (the bring-up recorder reads the same poses and
companion must not import sitl_harness); the simulator's modules import them from here.
"""

from __future__ import annotations

from companion.truth import TruthPose, truth_key

__all__ = ["TruthPose", "truth_key"]
