"""Triton interpreter support shared by the kernel modules (``TRITON_INTERPRET=1``, CPU)."""
from __future__ import annotations

import functools
import os

__all__ = ["interpreting", "patch_interpreter_loops"]


def interpreting() -> bool:
    """True when Triton kernels run through the interpreter on CPU tensors."""
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


@functools.cache
def patch_interpreter_loops() -> None:
    """Let the Triton 3.6 interpreter run ``range`` over runtime bounds with NumPy >= 2.4.

    Its scalars are 1-element arrays and ``int()`` of those raises on NumPy >= 2.4
    (triton-lang/triton#9171, fixed upstream after 3.6). This reads the single element
    instead, only when interpreting and only while the bug is present; compiled kernels are
    unaffected.
    """
    if not interpreting():
        return
    import numpy as np
    from triton.runtime import interpreter

    try:
        int(np.zeros(1, dtype=np.int32))
        return
    except TypeError:
        pass
    original = interpreter._patch_lang_tensor

    def patched(tensor, scope):
        original(tensor, scope)
        scope.set_attr(tensor, "__index__", lambda self: int(self.handle.data.reshape(-1)[0]))

    interpreter._patch_lang_tensor = patched
