"""Receptive fields: one stream layer per (overlapping) image patch, the first stage of a
hierarchy."""

from __future__ import annotations

import inspect
from typing import Any

import torch
from torch import Tensor, nn

from . import _native, directions
from ._layer import StatefulLayer
from ._validation import (
    check_is_init,
    check_not_meta,
    check_not_vmapped,
    check_streams,
    checked_samples,
)
from .ccipca import CCIPCA
from .incsfa import IncSFA


def _pair(name: str, value: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(value, int) and not isinstance(value, bool):
        pair = (value, value)
    elif (
        isinstance(value, tuple | list)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    ):
        pair = (int(value[0]), int(value[1]))
    else:
        raise TypeError(f"ReceptiveFields: {name} must be an int or an (h, w) pair, got {value!r}")
    if min(pair) < 1:
        raise ValueError(f"ReceptiveFields: {name} must be >= 1, got {value!r}")
    return pair


def field_index(
    image_size: tuple[int, int],
    field_size: tuple[int, int],
    stride: tuple[int, int],
    device: torch.device | str | None = None,
) -> Tensor:
    """``(F, h * w)`` flat pixel indices of every field, fields in row-major order of
    their top-left corners, pixels row-major inside a field (what ``unfold`` gives)."""
    (height, width), (h, w), (sh, sw) = image_size, field_size, stride
    pixels = torch.arange(height * width, device=device).reshape(height, width)
    grid = pixels.unfold(0, h, sh).unfold(1, w, sw)  # (gH, gW, h, w)
    return grid.reshape(-1, h * w)  # (F, h w)


class ReceptiveFields(StatefulLayer):
    """Split an image into receptive fields and run a stream layer on each of them.

    The image is cut into ``F`` fields of ``field_size`` pixels whose top-left corners
    are ``stride`` apart (they overlap when ``stride < field_size``), by one gather with
    the ``(F, h w)`` index of :func:`field_index`. Each field's pixels (row-major) go to
    a layer ``layer_cls(h * w, **layer_kwargs)``, e.g. :class:`~torch_incsfa.IncSFA` or
    :class:`~torch_incsfa.CCIPCA`, and the ``J`` outputs of the fields are concatenated
    field-major: field 0's ``J`` features, then field 1's, and so on, fields in
    row-major order of their positions.

    **Shared weights** (``share_weights=True``): one layer for every field. For a layer
    with parallel streams (:class:`~torch_incsfa.IncSFA`), the ``F`` fields are ``F``
    parallel streams of that layer: a call with ``(T, H, W)`` input is exactly the layer
    called on the ``(F, T, h w)`` stack of the fields (each time step is *one* update
    with the mean of the ``F`` field steps; temporal differences stay within a field).
    A layer without streams (:class:`~torch_incsfa.CCIPCA`, which has no temporal
    state) sees the fields of each time step one after the other, as consecutive
    samples. In eval mode both are the single layer applied to every field.

    **Independent weights** (default): ``F`` layers, one per field, in ``layers``. In
    eval mode the ``F`` affine maps are applied in one batched contraction. In
    training mode each field's layer learns from its own ``(T, h w)`` chunk, one call
    per field and chunk: on the CPU each call is one run of the layer's compiled loop
    over the ``T`` samples (see :doc:`performance`), so the Python cost is ``O(F)`` per
    call, not per sample; feed chunks rather than single images when throughput matters
    (``python -m benchmarks.receptive_fields`` measures it). A vectorised state with a
    leading field dimension was not built: the CCIPCA deflation is sequential over the
    components, so a batched PyTorch step costs hundreds of small kernels per sample,
    slower on the CPU than ``F`` runs of the compiled loop.

    Inputs are validated (shape, dtype, device, finiteness, ``is_init``) before any
    layer learns, so a rejected call leaves every buffer as it was.

    Args:
        layer_cls: the layer class, called as ``layer_cls(h * w, **layer_kwargs)``.
        image_size: ``H`` or ``(H, W)``.
        field_size: ``h`` or ``(h, w)``, at most the image size.
        stride: ``s`` or ``(s_h, s_w)``, at most the field size (no pixel left out
            between fields), and ``(H - h)`` must be a multiple of ``s_h`` (likewise for
            the width) so that the fields reach the last row and column.
        share_weights: one layer for all fields instead of one per field.
        **layer_kwargs: passed to every layer (including ``device`` and ``dtype``).

    Shape:
        - Input: one image :math:`(H W)` or :math:`(H, W)`; a stream :math:`(T, H W)` or
          :math:`(T, H, W)`; ``B`` parallel streams :math:`(B, T, H W)` or
          :math:`(B, T, H, W)` (layers with streams only in training mode).
        - ``is_init``: optional bool :math:`(T)` (:math:`(B, T)`), ``True`` where an
          episode starts; ignored by layers without temporal state.
        - Output: :math:`(F J)`, :math:`(T, F J)` or :math:`(B, T, F J)`. Eval mode is a
          pure affine map, differentiable with respect to the input, of images with any
          leading dims :math:`(..., H W)` or :math:`(..., H, W)` to :math:`(..., F J)`
          (safe under ``torch.vmap``; learning under ``vmap`` raises).

    Examples::

        >>> rf = ReceptiveFields(IncSFA, image_size=12, field_size=6, stride=3,
        ...                      out_features=2, whitening_dim=4)
        >>> rf.n_fields, rf.out_features
        (9, 18)
        >>> rf(torch.randn(50, 12, 12)).shape  # learns from 50 images
        torch.Size([50, 18])
    """

    def __init__(
        self,
        layer_cls: type[nn.Module],
        *,
        image_size: int | tuple[int, int],
        field_size: int | tuple[int, int],
        stride: int | tuple[int, int],
        share_weights: bool = False,
        **layer_kwargs: Any,
    ) -> None:
        super().__init__()
        image = _pair("image_size", image_size)
        field = _pair("field_size", field_size)
        step = _pair("stride", stride)
        for axis, name in enumerate(("height", "width")):
            if field[axis] > image[axis]:
                raise ValueError(
                    f"ReceptiveFields: field {name} {field[axis]} exceeds the image {name} "
                    f"{image[axis]} (field_size={field}, image_size={image})"
                )
            if step[axis] > field[axis]:
                raise ValueError(
                    f"ReceptiveFields: stride {step[axis]} exceeds the field {name} "
                    f"{field[axis]}: pixels between fields would be seen by no field "
                    f"(stride={step}, field_size={field})"
                )
            if (image[axis] - field[axis]) % step[axis]:
                raise ValueError(
                    f"ReceptiveFields: fields of {name} {field[axis]} with stride "
                    f"{step[axis]} do not end at the image border ({image[axis]}): "
                    f"(image - field) = {image[axis] - field[axis]} must be a multiple of the "
                    "stride, or the last pixels are seen by no field"
                )
        if "in_features" in layer_kwargs:
            raise TypeError("ReceptiveFields: in_features is set from field_size, do not pass it")
        self.image_size = image
        self.field_size = field
        self.stride = step
        self.share_weights = share_weights
        self.layer_cls = layer_cls
        self.grid_shape = tuple(
            (i - f) // s + 1 for i, f, s in zip(image, field, step, strict=True)
        )
        self.n_fields = self.grid_shape[0] * self.grid_shape[1]
        self.field_dim = field[0] * field[1]
        self.in_features = image[0] * image[1]
        device = layer_kwargs.get("device")
        # Not state: rebuilt from the hyperparameters, so kept out of the state_dict.
        self.register_buffer("index", field_index(image, field, step, device), persistent=False)
        n_layers = 1 if share_weights else self.n_fields
        self.layers = nn.ModuleList(
            layer_cls(self.field_dim, **layer_kwargs) for _ in range(n_layers)
        )
        for layer in self.layers:  # the fields tell their directions in one warning
            stage = getattr(layer, "whitening", layer)
            if isinstance(stage, CCIPCA):
                stage.__dict__["_directions_told_by_fields"] = True
        first = self.layers[0]
        features = getattr(first, "out_features", None) or getattr(first, "n_components", None)
        if not isinstance(features, int):
            raise TypeError(
                f"ReceptiveFields: {layer_cls.__name__} has neither out_features nor n_components"
            )
        self.field_features = features
        self.out_features = self.n_fields * features
        self._temporal = "is_init" in inspect.signature(first.forward).parameters
        self._streams = hasattr(first, "n_streams")

    # --- helpers -------------------------------------------------------------------
    def reset_running_stats(self) -> None:
        """Forget everything learned, in every field's layer (in place)."""
        for layer in self.layers:
            layer.reset_running_stats()
        self._unsettle()

    @torch.no_grad()
    def solve_(self) -> ReceptiveFields:
        """Solve every field's features now, from all of its statistics
        (:meth:`IncSFA.solve_ <torch_incsfa.IncSFA.solve_>`), and return ``self``: at the
        end of a stream, so that the fields' maps are of all of it and not of their last
        periodic solve. :func:`torch_incsfa.lineage.solve_stack_` does it for the layers
        of a stack that it should.

        Raises:
            TypeError: the fields' layer has no ``solve_`` (a
                :class:`~torch_incsfa.CCIPCA` learns its map step by step).
            ValueError: under ``rule='cimca'`` (nothing to solve); no field changes.
        """
        if not hasattr(self.layers[0], "solve_"):
            raise TypeError(
                f"ReceptiveFields.solve_: the fields' layer {self.layer_cls.__name__} has no "
                "solve_ (it learns its map step by step; there is nothing to solve)"
            )
        for layer in self.layers:  # alike: the first raises before any field changes
            layer.solve_()
        return self

    @property
    def _solves(self) -> bool:
        return all(getattr(layer, "_solves", False) for layer in self.layers)

    def reset_stream(self) -> None:
        """The next sample starts a new episode in every field."""
        for layer in self.layers:
            if hasattr(layer, "reset_stream"):
                layer.reset_stream()

    def _split(self, x: object, *, any_lead: bool = False) -> tuple[Tensor, tuple[int, ...]]:
        """Validate the metadata of ``x``; return it flattened to ``(*lead, H W)`` and
        its leading shape ``()``, ``(T,)`` or ``(B, T)`` (any leading shape with
        ``any_lead``: the eval map acts image by image)."""
        height, width = self.image_size
        if not isinstance(x, Tensor):
            raise TypeError(
                f"ReceptiveFields: expected a torch.Tensor input, got {type(x).__name__}"
            )
        if not x.is_floating_point():
            raise TypeError(
                f"ReceptiveFields: expected a floating-point input, got dtype {x.dtype}; "
                "convert it with x.float() first"
            )
        accepted = (
            f"images of {height}x{width} as (*, {height * width}) or (*, {height}, {width}), "
            + ("with any leading dims *" if any_lead else "with * = (), (T,) or (B, T)")
        )
        most = x.dim() if any_lead else 3
        if 1 <= x.dim() <= most and x.shape[-1] == height * width:
            lead = tuple(x.shape[:-1])
        elif 2 <= x.dim() <= most + 1 and tuple(x.shape[-2:]) == (height, width):
            lead = tuple(x.shape[:-2])
            x = x.reshape(*lead, height * width)
        elif not 1 <= x.dim() <= most:
            raise ValueError(
                f"ReceptiveFields: expected {accepted}, got {x.dim()}-d input of shape "
                f"{tuple(x.shape)}"
            )
        else:
            raise ValueError(
                f"ReceptiveFields: expected trailing size in_features={height * width}, got "
                f"input of shape {tuple(x.shape)} (accepted: {accepted})"
            )
        if x.device != self._device and self._device.type != "meta":
            raise RuntimeError(
                f"ReceptiveFields: input is on {x.device} but the layer is on {self._device}"
            )
        return x, lead

    def fields(self, x: Tensor) -> Tensor:
        """The receptive fields of ``x``: ``(*lead, F, h w)``, a differentiable gather."""
        return self._gather(self._split(x)[0])

    def _gather(self, flat: Tensor) -> Tensor:
        # One index_select (3x faster than advanced indexing with the 2-d index on CPU).
        picked = torch.index_select(flat, -1, self.index.reshape(-1))  # (*lead, F h w)
        return picked.reshape(*flat.shape[:-1], self.n_fields, self.field_dim)

    def _check_is_init(self, is_init: object, lead: tuple[int, ...]) -> Tensor | None:
        if is_init is None:
            return None
        steps = lead[-1] if lead else 1
        streams = lead[0] if len(lead) == 2 else None
        return check_is_init("ReceptiveFields", is_init, steps, self._device, streams)

    def _check_layer_supports(self, lead: tuple[int, ...]) -> None:
        if len(lead) == 2 and not self._streams:
            raise ValueError(
                f"ReceptiveFields: (B, T, ...) input needs a layer with parallel streams; "
                f"{self.layer_cls.__name__} learns from (T, ...) only"
            )

    # --- learning ------------------------------------------------------------------
    @torch.no_grad()
    def update(self, x: Tensor, is_init: Tensor | None = None) -> None:
        """Learn from ``x`` regardless of the training flag (see :meth:`forward`)."""
        self._learn(x, is_init, collect=False)

    def _learn(self, x: Tensor, is_init: Tensor | None, collect: bool) -> Tensor | None:
        # Validate everything before the first layer learns.
        self._note_input(x)
        check_not_vmapped("ReceptiveFields", x)  # first: under vmap the shape is not the real one
        check_not_meta("ReceptiveFields", self._device)
        flat, lead = self._split(x)
        self._check_layer_supports(lead)
        starts = self._check_is_init(is_init, lead)
        check_streams("ReceptiveFields", flat)
        if flat.numel() == 0:  # T = 0: nothing to learn, and no buffer changes
            return flat.new_zeros(*lead, self.n_fields, self.field_features) if collect else None
        # The fields see subsets of the pixels: the fields' size sets the limit.
        flat, magnitude = checked_samples(
            "ReceptiveFields", flat, self._stats_dtype, self.field_dim
        )
        fields = self._gather(flat)  # (*lead, F, d)
        steps = lead[-1] if lead else 1
        if self.share_weights:
            learn = lambda: self._learn_shared(fields, lead, starts, collect)  # noqa: E731
        else:
            learn = lambda: self._learn_independent(fields, starts, collect)  # noqa: E731
        y = self._guarded(magnitude, steps, learn)
        self._tell_directions()
        self._check_map()
        return y

    def _tell_directions(self) -> None:
        """Each field whose input has fewer directions than its components says so once
        (a field of constant pixels, a wall; see :mod:`torch_incsfa.directions`), also
        when the fields learn in one native call rather than through their own. The
        fields told in one call share one warning (fields of the same size and layer
        class, so they differ only in the directions they have shown)."""
        told: dict[int, int] = {}
        for index, layer in enumerate(self.layers):
            stage = getattr(layer, "whitening", layer)
            started = stage._directions_to_tell() if isinstance(stage, CCIPCA) else None
            if started is not None:
                told[index] = started
        if told:
            layer = self.layers[next(iter(told))]
            stage = getattr(layer, "whitening", layer)
            name = "whitening_dim" if stage is not layer else "n_components"
            features = getattr(layer, "out_features", None) if stage is not layer else None
            directions.tell_fields(told, len(self.layers), int(stage.n_samples),
                                   f"{name}={stage.n_components}", features)  # fmt: skip

    def _call(self, layer: nn.Module, x: Tensor, starts: Tensor | None, collect: bool):
        kwargs = {"is_init": starts} if self._temporal and starts is not None else {}
        if collect:
            # Children follow this module's training flag; one set to eval on its own
            # (frozen) only maps.
            return layer(x, **kwargs)
        layer.update(x, **kwargs)
        return None

    def _learn_independent(
        self, fields: Tensor, starts: Tensor | None, collect: bool
    ) -> Tensor | None:
        native = self._fields_loop(fields, collect)
        if native is not None:
            return self._learn_fields_native(native, fields, starts, collect)
        outputs = [self._call(layer, fields[..., f, :], starts, collect)  # (*lead, J)
                   for f, layer in enumerate(self.layers)]  # fmt: skip
        return torch.stack(outputs, dim=-2) if collect else None  # (*lead, F, J)

    def _fields_loop(self, fields: Tensor, collect: bool) -> Any:
        """The native module when all fields can learn in one compiled call, else
        ``None``: IncSFA layers on the native backend, one stream, learning, without a
        segment hook (e.g. data-parallel merges: their own calls cut the chunks for it),
        and agreeing on everything the loop reads besides their buffers (they do as
        constructed; a layer edited apart takes the per-layer path)."""
        first = self.layers[0]
        if not isinstance(first, IncSFA) or fields.dim() > 3:
            return None
        native = _native.select("IncSFA", first.backend, first.mca_weights.device)
        if native is None:
            return None

        def config_of(layer: IncSFA) -> tuple:
            # The hyperparameter record holds the rule and its settings (the rates too):
            # the loop takes the first layer's, with its sizes and dtype.
            return (layer.hyper, layer.out_features, layer.whitening_dim, layer.training,
                    layer.mca_weights.dtype, layer.backend)  # fmt: skip

        config = config_of(first)
        if not config[0].as_constructed:
            return None
        for layer in self.layers:
            if not isinstance(layer, IncSFA):
                return None
            if collect and not layer.training:  # a frozen layer only maps
                return None
            if layer.segment_hook is not None or config_of(layer) != config:
                return None
        return native

    def _learn_fields_native(
        self, native: Any, fields: Tensor, starts: Tensor | None, collect: bool
    ) -> Tensor | None:
        """All fields in one call of the compiled loop (``incsfa_fields_loop``, fields
        spread over torch's threads)."""
        first = self.layers[0]
        lead = fields.shape[:-2]
        # (T, F, d) as gathered (no copy): the loop reads field f's rows F d apart.
        x = fields.reshape(-1, self.n_fields, self.field_dim).to(first.mca_weights.dtype)
        x = x.contiguous()
        for layer in self.layers:
            layer.set_streams(1)
        out_shape = (x.shape[0], self.n_fields, first.out_features)
        out = x.new_empty(out_shape if collect else (0,))
        states = [layer.state for layer in self.layers]
        lrs = [first.learning_rates()] * self.n_fields
        _native.run_incsfa_fields(native, x, starts, states, lrs, first.hyper, out)
        if not collect:
            return None
        return out.reshape(*lead, self.n_fields, -1).to(fields.dtype)  # (*lead, F, J)

    def _learn_shared(
        self, fields: Tensor, lead: tuple[int, ...], starts: Tensor | None, collect: bool
    ) -> Tensor | None:
        layer, n_fields, d = self.layers[0], self.n_fields, self.field_dim
        if not self._streams:
            # Fields of one time step in turn, as consecutive samples: (T F, d).
            y = self._call(layer, fields.reshape(-1, d), None, collect)
            return None if y is None else y.reshape(*lead, n_fields, -1)  # (*lead, F, J)
        if not lead:  # one image: F streams of one step
            streams, stream_starts = fields.unsqueeze(1), None  # (F, 1, d)
            if starts is not None:
                stream_starts = starts.expand(n_fields, 1)
        elif len(lead) == 1:  # (T, F, d) -> (F, T, d)
            streams = fields.transpose(0, 1)
            stream_starts = None if starts is None else starts.expand(n_fields, -1)
        else:  # (B, T, F, d) -> (B F, T, d), stream b * F + f
            b, t = lead
            streams = fields.permute(0, 2, 1, 3).reshape(b * n_fields, t, d)
            stream_starts = None if starts is None else starts.repeat_interleave(n_fields, 0)
        y = self._call(layer, streams, stream_starts, collect)  # (S, T, J)
        if y is None:
            return None
        if not lead:
            return y.squeeze(1)  # (F, J)
        if len(lead) == 1:
            return y.transpose(0, 1)  # (T, F, J)
        return y.reshape(lead[0], n_fields, lead[1], -1).transpose(1, 2)  # (B, T, F, J)

    # --- the eval-mode map ---------------------------------------------------------
    def _affine_maps(self) -> tuple[Tensor, Tensor] | None:
        """``(means (L, d), matrices (L, J, d))`` of the layers' eval maps
        ``y = (x - mean) @ matrix.T``, or ``None`` for a layer type without one."""
        means, matrices = [], []
        for layer in self.layers:
            if not isinstance(layer, IncSFA | CCIPCA):
                return None
            means.append(layer.mean)
            matrices.append(layer.weight)
        return torch.stack(means), torch.stack(matrices)

    def _map(self, fields: Tensor) -> Tensor:
        maps = self._affine_maps()
        if maps is None:  # an unknown layer type: its own eval forward, field by field
            layers = (
                self.layers
                if len(self.layers) == self.n_fields
                else [self.layers[0]] * self.n_fields
            )
            outputs = [layer(fields[..., f, :]) for f, layer in enumerate(layers)]
            return torch.stack(outputs, dim=-2)
        means, matrices = maps
        centred = fields.to(means.dtype) - means  # (*lead, F, d) - (L, d)
        # (*lead, F, d) x (L, J, d) -> (*lead, F, J), L = 1 broadcasts over the fields
        return torch.einsum("...fd,fjd->...fj", centred, matrices.expand(self.n_fields, -1, -1))

    def forward(self, x: Tensor, is_init: Tensor | None = None) -> Tensor:
        """Features of every field, concatenated; in training mode learn first."""
        learn = self.training and not self._waits(x)  # settled, or waiting (lineage)
        if learn:
            with torch.no_grad():
                y = self._learn(x, is_init, collect=True)
            assert y is not None
            lead = tuple(y.shape[:-2])
        else:
            flat, lead = self._split(x, any_lead=True)
            if is_init is not None:  # accepted for symmetry with training mode, unused
                steps, streams = (lead[-1], lead[:-1] or None) if lead else (1, None)
                check_is_init("ReceptiveFields", is_init, steps, self._device, streams)
            y = self._map(self._gather(flat))
        return self._publish(y.reshape(*lead, self.out_features).to(x.dtype), x, learn)

    # --- versions of the output map (torch_incsfa.lineage) --------------------------
    def _learn_as_stacked(self, stacked: bool) -> None:
        for layer in self.layers:  # they learn through this container, never on their own
            layer._learn_as_stacked(stacked)

    def _lineage_layers(self) -> list[StatefulLayer]:
        return [self, *(layer for layer in self.layers if isinstance(layer, StatefulLayer))]

    def _map_layers(self) -> list[StatefulLayer]:
        # One field of F turning moves 1/F of the input above: the drift is averaged.
        layers = list(self.layers)
        return layers if all(isinstance(layer, StatefulLayer) for layer in layers) else []

    def _map_inputs(self) -> int:
        return int(getattr(self.layers[0], "in_features", 0))  # a field's pixels

    def _map_clock(self) -> tuple[int, int]:
        layer = self.layers[0]
        return layer._map_clock() if isinstance(layer, StatefulLayer) else (0, 1)

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"layer={self.layer_cls.__name__}, image_size={self.image_size}, "
            f"field_size={self.field_size}, stride={self.stride}, n_fields={self.n_fields}, "
            f"share_weights={self.share_weights}"
        )
