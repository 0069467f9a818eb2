"""The native training step: :meth:`Trainer.joint_step` for the moving target as one C++ /
OpenMP pass (``native=true``; docs/performance.md).

:func:`native_step` returns the step for a trainer, or the reason it does not apply;
:mod:`.build` compiles and loads the library at first use.
"""

from dcm_torchrl.native.build import NativeUnavailable
from dcm_torchrl.native.step import NativeStep, native_step, unsupported

__all__ = ["NativeStep", "NativeUnavailable", "native_step", "unsupported"]
