"""Input checks shared by the stream layers; all of them run before any buffer changes."""

from __future__ import annotations

import math

import torch
from torch import Tensor

_REDUCED_PRECISION = (torch.float16, torch.bfloat16)


def check_stream_input(
    layer: str,
    x: object,
    in_features: int,
    device: torch.device,
    *,
    streams: bool = False,
    batch_dims: bool = False,
) -> Tensor:
    """Validate the shape, dtype and device of a layer input (never its values).

    Shape and dtype checks read only metadata, so they are safe under ``torch.vmap``.

    Args:
        streams: also accept ``(B, T, in_features)``, ``B`` parallel streams.
        batch_dims: accept ``(..., in_features)`` with any number of leading dims (the
            eval-mode maps, which act row by row; torchrl passes ``[B, T]`` batches).

    Returns:
        ``x`` itself, known to be a floating tensor of shape ``(in_features,)``,
        ``(T, in_features)`` (or ``(B, T, in_features)`` with ``streams``, or
        ``(..., in_features)`` with ``batch_dims``) on ``device``.
    """
    if not isinstance(x, Tensor):
        raise TypeError(f"{layer}: expected a torch.Tensor input, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(
            f"{layer}: expected a floating-point input, got dtype {x.dtype}; "
            "convert it with x.float() first"
        )
    if x.dim() == 0 or (not batch_dims and x.dim() not in ((1, 2, 3) if streams else (1, 2))):
        if batch_dims:
            shapes = "(..., in_features)"
        elif streams:
            shapes = "(in_features,), (T, in_features) or (B, T, in_features)"
        else:
            shapes = "(in_features,) or (T, in_features)"
        raise ValueError(
            f"{layer}: expected input of shape {shapes}, "
            f"got {x.dim()}-d input of shape {tuple(x.shape)}"
        )
    if x.shape[-1] != in_features:
        raise ValueError(
            f"{layer}: expected trailing size in_features={in_features}, "
            f"got input of shape {tuple(x.shape)}"
        )
    if x.device != device and device.type != "meta":
        raise RuntimeError(f"{layer}: input is on {x.device} but the layer is on {device}")
    return x


def check_not_meta(layer: str, device: torch.device) -> None:
    """Refuse to learn on the meta device: it has shapes and no values (the statistics'
    first data-dependent step would fail with ``.item() cannot be called on meta
    tensors``). Eval mode still maps meta tensors to meta outputs (shape inference)."""
    if device.type == "meta":
        raise RuntimeError(
            f"{layer}: cannot learn on the meta device (its buffers hold no values); "
            "materialise the layer first, e.g. layer.to_empty(device='cpu') followed by "
            "load_state_dict(...), or build it on a real device"
        )


def check_number(
    layer: str,
    name: str,
    value: object,
    *,
    above: float | None = None,
    at_least: float | None = None,
    optional: bool = False,
    integer: bool = False,
) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite real number (an int if
    ``integer``) ``> above`` / ``>= at_least``, or ``None`` when ``optional``. NaN fails
    every comparison, so it would pass a plain ``value <= 0`` test: checked here."""
    if value is None and optional:
        return
    kind = int if integer else (int, float)
    ok = isinstance(value, kind) and not isinstance(value, bool) and math.isfinite(value)
    if ok and above is not None:
        ok = value > above
    if ok and at_least is not None:
        ok = value >= at_least
    if not ok:
        need = "an int" if integer else "a finite number"
        if above is not None:
            need += f" > {above:g}"
        if at_least is not None:
            need += f" >= {at_least:g}"
        raise ValueError(
            f"{layer}: {name} must be {need}{' or None' if optional else ''}, got {value!r}"
        )


def check_not_vmapped(layer: str, x: object) -> None:
    """Refuse to learn under ``torch.vmap``: an update writes the buffers one time step
    after another, which has no batched meaning (and would fail on the first
    data-dependent branch with an obscure message)."""
    if isinstance(x, Tensor) and torch._C._functorch.is_batchedtensor(x):
        raise RuntimeError(
            f"{layer}: cannot learn under torch.vmap (training-mode forward and update() "
            "write the buffers step by step); call .eval() for the pure map that vmap can "
            "batch (torchrl's value estimators call it that way) and learn outside vmap "
            "with layer.update(x)"
        )


def magnitude_limit(dtype: torch.dtype, in_features: int) -> float:
    """The largest ``|x|`` a layer learns from with statistics of ``dtype``.

    Second moments grow like ``in_features |x|^2`` and CCIPCA's squared norms (a
    component's norm is its eigenvalue) like ``in_features^2 |x|^4``, so inputs up to
    ``max^(1/4) / (2 sqrt(in_features))`` keep every buffer finite with a margin
    (float32, ``in_features = 900``: 7.2e7; unchecked, the room stream's statistics
    overflowed from 1e10 on, and above 1e19 no component ever started).
    """
    return torch.finfo(dtype).max ** 0.25 / (2 * math.sqrt(in_features))


def checked_samples(
    layer: str, x: Tensor, dtype: torch.dtype, in_features: int
) -> tuple[Tensor, float]:
    """``x`` cast to the statistics ``dtype``, after checking the values the statistics
    will see: finite *in that dtype* (1e39 is finite in float64, inf in float32) and
    within :func:`magnitude_limit`; and its largest ``|x|``. Reads values: call it only
    outside ``torch.vmap``.

    Raises:
        ValueError: naming the problem; nothing has been updated yet.
    """
    # Contiguous first: the loops need it anyway, and a reduction over a strided view
    # (a time slice of (B, T, I) streams) costs 4x more.
    samples = x.to(dtype).contiguous()
    if samples.numel() == 0:
        return samples, 0.0
    # One pass in the common case: min and max are NaN if anything is.
    low, high = torch.aminmax(samples)
    limit = magnitude_limit(dtype, in_features)
    largest = torch.maximum(-low, high)
    if bool(largest <= limit):
        return samples, float(largest)
    finite = torch.isfinite(x)
    if not bool(finite.all()):
        bad = int((~finite).sum())
        raise ValueError(
            f"{layer}: input contains NaN or inf ({bad} non-finite value"
            f"{'s' if bad != 1 else ''}); no statistics were updated"
        )
    largest = float(x.abs().max())
    advice = (
        "no statistics were updated; scale the input down, or keep the statistics in "
        "float64 (build the layer with dtype=torch.float64)"
    )
    if not bool(torch.isfinite(samples).all()):
        raise ValueError(
            f"{layer}: input holds values the statistics dtype {dtype} cannot hold "
            f"(largest |x| = {largest:.3g}, {dtype} ends at {torch.finfo(dtype).max:.3g}); "
            f"{advice}"
        )
    raise ValueError(
        f"{layer}: input magnitude {largest:.3g} exceeds {limit:.3g}, the largest for "
        f"which {dtype} statistics of in_features={in_features} stay finite (their "
        f"squared norms grow like in_features^2 |x|^4); {advice}"
    )


def check_streams(layer: str, x: Tensor) -> None:
    """Refuse ``(0, T, I)``: zero parallel streams (the per-stream buffers cannot be
    resized to nothing, and the step averages would divide by zero)."""
    if x.dim() == 3 and x.shape[0] == 0:
        raise ValueError(
            f"{layer}: input of shape {tuple(x.shape)} has no streams (B = 0); pass "
            "(B, T, in_features) with B >= 1, or skip the call"
        )


def check_is_init(
    layer: str,
    is_init: object,
    steps: int,
    device: torch.device,
    streams: int | tuple[int, ...] | None = None,
) -> Tensor:
    """Validate an episode-start mask: a bool tensor of shape ``(T,)``, or ``(B, T)``
    when the input holds ``streams = B`` parallel streams (``(..., T)`` for a tuple of
    leading dims, as eval mode accepts)."""
    if not isinstance(is_init, Tensor):
        raise TypeError(f"{layer}: is_init must be a bool tensor, got {type(is_init).__name__}")
    if is_init.dtype != torch.bool:
        raise TypeError(f"{layer}: is_init must have dtype torch.bool, got {is_init.dtype}")
    if streams is None and tuple(is_init.shape) != (steps,):
        raise ValueError(
            f"{layer}: is_init must have shape (T,) = ({steps},) to match the input, "
            f"got shape {tuple(is_init.shape)}"
        )
    lead = (streams,) if isinstance(streams, int) else streams
    if lead is not None and tuple(is_init.shape) != (*lead, steps):
        name = "(B, T)" if len(lead) == 1 else "(..., T)"
        raise ValueError(
            f"{layer}: is_init must have shape {name} = {(*lead, steps)} to match the "
            f"input, got shape {tuple(is_init.shape)}"
        )
    return is_init.to(device)


def is_reduced_precision(dtype: torch.dtype) -> bool:
    return dtype in _REDUCED_PRECISION


def check_expansion_input(layer: str, x: object, in_features: int, device: torch.device) -> None:
    """The input of a stateless expansion: a finite floating-point tensor ``(*, in_features)``
    on ``device`` (that of the expansion's buffers)."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{layer}: expected a tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{layer}: expected a floating-point input, got {x.dtype}")
    if x.dim() == 0 or x.shape[-1] != in_features:
        raise ValueError(
            f"{layer}: expected trailing size in_features={in_features}, "
            f"got input of shape {tuple(x.shape)}"
        )
    if x.device != device:
        raise ValueError(f"{layer}: input on {x.device}, the buffers on {device}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{layer}: the input holds NaN or infinite values")
