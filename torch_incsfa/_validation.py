"""Input checks shared by the stream layers; all of them run before any buffer changes."""

from __future__ import annotations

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


def check_finite(layer: str, x: Tensor) -> None:
    """Raise if ``x`` holds NaN or inf. Reads values: call it only outside ``torch.vmap``."""
    # One reduction instead of an elementwise mask: any NaN or inf makes the sum
    # non-finite. A finite input whose sum overflows only sends us to the exact check
    # below, which then passes. (Half precision is summed in float32: 65504 is near.)
    total = x.sum(dtype=torch.float64 if x.dtype == torch.float64 else torch.float32)
    if bool(torch.isfinite(total)):
        return
    finite = torch.isfinite(x)
    if not bool(finite.all()):
        bad = int((~finite).sum())
        raise ValueError(
            f"{layer}: input contains NaN or inf ({bad} non-finite value"
            f"{'s' if bad != 1 else ''}); no statistics were updated"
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


def statistics_dtype(x: Tensor, stats_dtype: torch.dtype) -> Tensor:
    """Cast an input to the layer's statistics dtype (half/bfloat16 inputs are upcast)."""
    return x.to(stats_dtype)


def is_reduced_precision(dtype: torch.dtype) -> bool:
    return dtype in _REDUCED_PRECISION
