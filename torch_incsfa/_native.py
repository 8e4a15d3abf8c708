"""The native CPU backend: the layers' inner loops in C++, compiled on first use.

The per-sample rules are sequential (over time, and over components inside CCIPCA's
deflation), so in PyTorch a step is a long chain of tiny operations, each paying the
dispatcher. ``csrc/stream.cpp`` runs a whole chunk of samples in one call instead.

It is built just in time with :func:`torch.utils.cpp_extension.load` (``ninja``, a
dependency of the package, and a C++ compiler) and cached by PyTorch in
``$TORCH_EXTENSIONS_DIR`` (default ``~/.cache/torch_extensions``), so only the first
process on a machine pays the ~1 minute build. Building from ``pyproject.toml`` would
need torch inside pip's isolated build environment, which would pull an unpinned
(CUDA) torch.

Backends, per layer (``backend=`` argument) or for every ``"auto"`` layer through the
environment variable ``TORCH_INCSFA_BACKEND``:

* ``"auto"``: the native loops when they are available and the layer is on the CPU,
  else the PyTorch path (with a one-time warning saying why);
* ``"native"``: the native loops, or an error;
* ``"torch"``: the pure PyTorch reference path (per-sample calls of
  :func:`~torch_incsfa.ccipca_update` and :func:`~torch_incsfa.cimca_update`).
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import threading
import warnings
from pathlib import Path
from types import ModuleType

import torch

BACKENDS = ("auto", "native", "torch")
_SOURCE = Path(__file__).resolve().parent / "csrc" / "stream.cpp"
_ENV = "TORCH_INCSFA_BACKEND"
_log = logging.getLogger(__name__)

_lock = threading.Lock()
_module: ModuleType | None = None
_error: str | None = None
_warned: set[str] = set()


def check_backend(layer: str, backend: str) -> str:
    """Validate a ``backend=`` argument."""
    if backend not in BACKENDS:
        raise ValueError(f"{layer}: backend must be one of {BACKENDS}, got {backend!r}")
    return backend


def _cpu_tag() -> str:
    # -march=native code must not be reused by a machine with other instructions (a
    # shared home directory): the CPU's feature flags are part of the extension name.
    try:
        text = Path("/proc/cpuinfo").read_text()
        flags = next((line for line in text.splitlines() if line.startswith("flags")), "")
    except OSError:
        import platform

        flags = platform.processor() + platform.machine()
    return hashlib.sha1(flags.encode()).hexdigest()[:8]


def _ninja_on_path() -> None:
    # cpp_extension runs `ninja` from PATH; the pip package's binary is not on it when
    # the virtualenv's python is called without activating the environment.
    if shutil.which("ninja") is None:
        try:
            import ninja

            os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
        except ImportError:
            pass


def _build() -> ModuleType:
    from torch.utils import cpp_extension

    _ninja_on_path()
    # -fno-math-errno: sqrt may not touch errno, so loops around it still vectorise;
    # -ffp-contract=fast: fused multiply-adds (one rounding instead of two).
    base = ["-O3", "-fopenmp-simd", "-ffp-contract=fast", "-fno-math-errno"]
    # 512-bit vectors where the CPU has them (GCC's default tuning stops at 256): the
    # fused component pass is ~20% faster; elsewhere the option does nothing.
    native = [*base, "-march=native", "-mprefer-vector-width=512"]
    attempts = [(f"native_{_cpu_tag()}", native), ("portable", base)]
    errors = []
    for kind, flags in attempts:
        try:
            return cpp_extension.load(
                name=f"torch_incsfa_stream_{kind}", sources=[str(_SOURCE)], extra_cflags=flags
            )
        except Exception as exc:  # any build failure means: try the next, then fall back
            errors.append(f"{kind} build: {type(exc).__name__}: {str(exc).strip()[-400:]}")
    raise RuntimeError("; ".join(errors))


def native_module() -> ModuleType | None:
    """The compiled extension, building it on first call; ``None`` if that failed."""
    global _module, _error
    if _module is not None or _error is not None:
        return _module
    with _lock:
        if _module is None and _error is None:
            try:
                _log.info("torch_incsfa: building the native kernels (once per machine)")
                _module = _build()
            except Exception as exc:
                _error = str(exc)
    return _module


def is_available() -> bool:
    """Whether the native CPU loops can be used (builds them if needed)."""
    return native_module() is not None


def _warn_once(key: str, message: str) -> None:
    if key not in _warned:
        _warned.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=4)


def select(layer: str, backend: str, device: torch.device) -> ModuleType | None:
    """The native module to run a layer's learning loop with, or ``None`` for PyTorch.

    Args:
        layer: the layer's name, for messages.
        backend: the layer's ``backend`` argument.
        device: the device of the layer's buffers.
    """
    if backend == "auto":
        backend = os.environ.get(_ENV, "auto")
        if backend not in BACKENDS:
            raise ValueError(f"{_ENV} must be one of {BACKENDS}, got {backend!r}")
    if backend == "torch" or device.type == "meta":
        return None
    if device.type != "cpu":
        if backend == "native":
            raise RuntimeError(f"{layer}: backend='native' runs on the CPU only, not {device}")
        _warn_once(
            f"device:{device.type}",
            f"torch_incsfa: the native kernels are CPU-only; {layer} on {device} uses the "
            "PyTorch path",
        )
        return None
    module = native_module()
    if module is None:
        if backend == "native":
            raise RuntimeError(f"{layer}: the native backend could not be built: {_error}")
        _warn_once(
            "build",
            "torch_incsfa: the native kernels could not be built, using the (much slower) "
            f"PyTorch path. Cause: {_error}",
        )
    return module
