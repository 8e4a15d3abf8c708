"""Behaviour shared by the stateful layers: dtype policy and strict checkpoint loading."""

from __future__ import annotations

import weakref
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from . import _checkpoint, lineage
from ._validation import is_reduced_precision
from .subspace import moments_dtype

Piece = tuple[int, int, "Callable[[], object] | None"]
"""``(start, stop, after)``: time steps ``start`` to ``stop - 1`` of a learning call, then
``after()`` unless it is ``None`` (see :attr:`StatefulLayer.segment_hook`)."""

SegmentHook = Callable[["StatefulLayer", int, int], "Sequence[Piece] | None"]
"""``hook(layer, done, steps)``: where to cut a learning call, and what to run between
its pieces (see :attr:`StatefulLayer.segment_hook`)."""


class NonFiniteStatistics(ValueError):
    """A learning call would have left a non-finite buffer; the state was put back."""


def _all_finite(tensors: list[Tensor]) -> bool:
    """Whether every element is finite: ``0 * x`` is 0, or NaN for NaN and inf, and one
    fused norm per list sees it (isfinite().all() per buffer costs ~10x more; a norm of
    the values themselves could overflow on large finite statistics)."""
    if not tensors:
        return True
    zeros = torch._foreach_mul(tensors, 0.0)
    return bool(torch.stack(torch._foreach_norm(zeros)).eq(0).all())


_VERSION_KEYS = (
    "_input_version",
    "_map_version",
    "_map_reference",
    "_stacked",
    "_map_previous",
    "_settled",
    "_calm",
    "_forget_until",
)
"""A layer's lineage (:mod:`torch_incsfa.lineage`): process state, outside the buffers."""


class StatefulLayer(nn.Module):
    """Base class of layers whose whole state is in (non-trainable) buffers.

    * Statistics never live in half precision: ``.half()`` / ``.to(torch.bfloat16)``
      leave floating buffers in float32 (inputs of reduced precision are upcast).
    * ``load_state_dict`` checks every buffer of the checkpoint (shape, finiteness)
      before copying any of them, so a mismatched checkpoint raises with a message
      naming the buffer and the layer's hyperparameters, and changes nothing. The check
      runs once per load, at the top-most layer, also inside a plain module (e.g.
      ``nn.Sequential``), and honours the caller's ``strict``.
    * Checkpoints record a format version; older ones are migrated on load
      (:mod:`torch_incsfa._checkpoint`), newer ones refused.
    """

    # --- the finiteness guard of a learning call ----------------------------------------
    # Validated inputs keep the statistics finite in the common case (magnitude_limit),
    # but floating point cannot resolve a sample orders of magnitude above what the layer
    # has seen (its residuals drown in rounding, and a later step can turn them into NaN).
    # Such a call, and every long one (where a copy of the state costs under 1 %), runs
    # on a copy of the state kept aside: if a buffer ends non-finite, the copy is put
    # back and the call raises. Short calls within the range seen before skip the copy
    # (it would cost ~40 % of a one-sample update).
    _GUARD_STEPS = 256
    _GUARD_RANGE = 10.0
    _seen_magnitude: float = 0.0  # per process, not state: a loaded layer starts at 0

    def _guarded(self, magnitude: float, steps: int, learn_call: Any) -> Any:
        def learn() -> Any:  # a restart for a moved input is part of the call, and undone with it
            layers = self._lineage_layers()
            versions = [{key: layer.__dict__[key] for key in _VERSION_KEYS
                         if key in layer.__dict__} for layer in layers]  # fmt: skip
            try:
                self._follow_input()
                return learn_call()
            except BaseException:
                for layer, kept in zip(layers, versions, strict=True):
                    for key in _VERSION_KEYS:
                        layer.__dict__.pop(key, None)
                    layer.__dict__.update(kept)
                self._learn_as_stacked(self.__dict__.get("_stacked", False))
                raise

        # Against the least any nested layer has seen: a container (ReceptiveFields)
        # guards whenever one of the layers it calls would, so that it can undo the
        # steps its layers took before one of them refused.
        seen = min(m._seen_magnitude for m in self.modules() if isinstance(m, StatefulLayer))
        if steps < self._GUARD_STEPS and magnitude <= self._GUARD_RANGE * seen:
            return learn()
        places = [(module, name) for module in self.modules()
                  for name, buf in module._buffers.items() if buf is not None]  # fmt: skip
        live = [module._buffers[name] for module, name in places]
        # One kept copy per layer, refilled in one fused call (allocating it anew each
        # time cost twice as much); re-made when the buffers' shapes change.
        copy = self.__dict__.get("_guard_copy")
        if copy is None or [(c.shape, c.dtype, c.device) for c in copy] != [
            (b.shape, b.dtype, b.device) for b in live
        ]:
            copy = [b.clone() for b in live]
            self.__dict__["_guard_copy"] = copy
        else:
            torch._foreach_copy_(copy, live)

        def restore() -> None:
            for (module, name), buf in zip(places, copy, strict=True):
                module._buffers[name] = buf
            del self.__dict__["_guard_copy"]  # now the live buffers

        try:
            result = learn()
        except NonFiniteStatistics:  # a nested layer undid its own call, not ours
            restore()
            raise
        if not _all_finite([b for b in self.buffers() if b.is_floating_point()]):
            bad = [name for name, buf in self.named_buffers()
                   if buf.is_floating_point() and not bool(torch.isfinite(buf).all())]  # fmt: skip
            restore()
            raise NonFiniteStatistics(
                f"{type(self).__name__}: this input made the statistics non-finite "
                f"({', '.join(bad)}): "
                f"its largest |x| = {magnitude:.3g} is far beyond what the layer has seen "
                f"(up to {self._seen_magnitude:.3g}), more than {self._stats_dtype} can "
                "resolve; no statistics were updated. Clip or rescale outliers, or keep the "
                "statistics in float64 (dtype=torch.float64)"
            )
        # Every nested layer has now seen it too (a container's layers see parts of it):
        # without this, IncSFA's own CCIPCA layers, which learn through IncSFA and never
        # through a call of their own, would keep the minimum at 0 and guard every call.
        for module in self.modules():
            if isinstance(module, StatefulLayer):
                module._seen_magnitude = max(module._seen_magnitude, magnitude)
        return result

    # --- a learning call in pieces: the segment hook ------------------------------------
    _takes_segment_hook = False
    """Whether this layer's learning calls consult :attr:`segment_hook` (the stream
    layers CCIPCA and IncSFA; a container passes its time steps to its layers)."""
    _segment_hook: SegmentHook | None = None  # per instance once set, in __dict__

    @property
    def segment_hook(self) -> SegmentHook | None:
        """An optional callable that cuts this layer's learning calls into pieces and runs
        something between them (``None``, the default: each call learns in one piece).

        ``hook(layer, done, steps)`` is called once per learning call, with ``done`` the
        time steps the layer has learned before it (CCIPCA's ``n_samples``, IncSFA's
        whitening's, which counts time steps of ``(B, T, I)`` input once) and ``steps``
        the call's. It returns ``None`` (learn the call at once) or ``(start, stop,
        after)`` triples covering ``range(steps)`` in order: the layer learns time steps
        ``start`` to ``stop - 1``, then calls ``after()`` unless it is ``None``. Cutting
        changes nothing by itself (a stream learned in pieces leaves the same buffers as
        in one call), so ``after`` sees the state of the stream right after ``stop``
        time steps however the stream was split into calls; it runs inside the call's
        finiteness guard. :func:`torch_incsfa.distributed.sync_every` sets one that
        merges with other ranks (a :class:`~torch_incsfa.distributed.SyncSchedule`).

        Per instance and execution policy, not state: not in the ``state_dict``. The
        ``repr`` shows the hook's ``extra_repr()`` if it has one. Set ``None`` to remove
        it; one hook per layer (setting one replaces the previous one)."""
        return self._segment_hook

    @segment_hook.setter
    def segment_hook(self, hook: SegmentHook | None) -> None:
        name = type(self).__name__
        if hook is not None and not self._takes_segment_hook:
            raise TypeError(f"{name}: takes no segment_hook (set one on the layers it holds)")
        if hook is not None and not callable(hook):
            raise TypeError(f"{name}: segment_hook must be callable or None, got {hook!r}")
        self.__dict__["_segment_hook"] = hook

    def _learn_in_pieces(
        self, hook: SegmentHook, done: int, steps: int, learn: Callable[[int, int], Any], dim: int
    ) -> Tensor | None:
        """``learn(start, stop)`` over the pieces ``hook`` cuts ``steps`` time steps into
        (after ``done``), running each piece's ``after``; the outputs (``None`` when
        ``learn`` collects none) concatenated along ``dim``."""
        pieces = hook(self, done, steps)
        if pieces is None:
            return learn(0, steps)
        pieces = list(pieces)
        bounds = [0] + [stop for _, stop, _ in pieces]
        if bounds[-1] != steps or any(
            start != bounds[i] or stop < start for i, (start, stop, _) in enumerate(pieces)
        ):
            raise ValueError(
                f"{type(self).__name__}: segment_hook returned pieces that do not cover the "
                f"call's {steps} time steps in order: {[(a, b) for a, b, _ in pieces]}"
            )
        outputs = []
        for start, stop, after in pieces:
            outputs.append(learn(start, stop))
            if after is not None:
                after()
        return None if outputs[0] is None else torch.cat(outputs, dim)

    def _segment_hook_repr(self) -> str:
        """``", " + the hook's extra_repr()`` for the layer's ``extra_repr`` (or ``""``)."""
        describe = getattr(self._segment_hook, "extra_repr", None)
        text = describe() if callable(describe) else ""
        return f", {text}" if text else ""

    # --- versions of the output map (torch_incsfa.lineage) ------------------------------
    map_tolerance: float | None = lineage.DEFAULT_TOLERANCE
    """Drift of the output span (:func:`~torch_incsfa.lineage.subspace_drift`) at which the
    layer publishes a new version of its map, restarting the layers that learn from its
    outputs; ``None``: never (a class default, settable per layer)."""

    settle_tolerance: float | None = lineage.SETTLE_TOLERANCE
    """Drift of the output span per 1,000 samples between two checks of the map below
    which the layer settles, once a learning layer reads its outputs and its own input
    is fixed (:mod:`torch_incsfa.lineage`); ``None``: never (its consumers do not wait
    for it). A class default, settable per layer."""

    settle_after: int = lineage.SETTLE_AFTER
    """Samples a layer learns before it may settle
    (:data:`~torch_incsfa.lineage.SETTLE_AFTER`; a class default, settable per layer)."""

    @property
    def settled(self) -> bool:
        """Whether the layer has settled: in training mode it only maps, as in eval mode
        (process state, not in the ``state_dict``: ``reset_running_stats()`` and loading
        a checkpoint make it learn again until it settles anew)."""
        return bool(self.__dict__.get("_settled", False))

    def _unsettle(self) -> None:
        """Learn again (after a reset or a load): settling starts over."""
        self.__dict__.pop("_settled", None)
        self.__dict__.pop("_map_previous", None)
        self.__dict__.pop("_calm", None)

    @property
    def _solves(self) -> bool:
        """Whether ``solve_()`` brings the map up to the statistics (the eigen rule);
        a layer that learns its map step by step has nothing to solve."""
        return False

    def _waits(self, x: object) -> bool:
        """In training mode: map ``x`` without learning from it. A settled layer only
        maps; one whose input comes from layers that may still settle waits for them if
        a learning layer reads it (it settles from a fixed input in its turn), and
        otherwise (a stack's top) while they are not calm (:mod:`torch_incsfa.lineage`).
        Tells the layers that made ``x`` that a layer reads them, and notes whether this
        call's outputs come from a calm map (the map as it is before the call learns)."""
        for ref in lineage.makers_of(x):
            maker = ref()
            if maker is not None:
                maker.__dict__["_consumed"] = True
        calm = self.__dict__.get("_calm", False)
        self.__dict__["_moving_before"] = not (self.settled or calm)
        if self.settled:
            return True
        if not lineage.waiting_of(x):
            return False
        return lineage.moving_of(x) or self.__dict__.get("_consumed", False)

    def _lineage_layers(self) -> list[StatefulLayer]:
        """The layers whose lineage state a learning call may change (a rejected call
        puts it back): the layer's own; a container's fields keep their own forgetting."""
        return [self]

    def _map_layers(self) -> list[StatefulLayer]:
        """The layers whose output maps make this one's output (averaged drift)."""
        return [self]

    def _map_geometry(self) -> tuple[Tensor, Tensor, Tensor] | None:
        """``(weight (J, I), basis (K, I), covariance (K, K))``: the output map and the
        input's covariance in a basis of its principal subspace; ``None``: no linear map."""
        return None

    def _map_clock(self) -> tuple[int, int]:
        """``(samples learned, samples between two checks of the map)``."""
        raise NotImplementedError

    def _note_input(self, x: object) -> None:
        """Remember the version ``x`` carries until the learning call follows it."""
        self.__dict__["_pending_input"] = lineage.version_of(x)
        self.__dict__["_pending_learning"] = lineage.learning_of(x)

    def _learn_as_stacked(self, stacked: bool) -> None:
        """Hook: the coming learning call's input was made by layers that learned while
        making it (``stacked``), or is raw data or a frozen layer's output (IncSFA's
        automatic amnesia)."""

    def _follow_input(self) -> None:
        version = self.__dict__.pop("_pending_input", None)
        stacked = bool(self.__dict__.pop("_pending_learning", False))
        self.__dict__["_stacked"] = stacked
        self._learn_as_stacked(stacked)
        if version is None:
            return
        seen = self.__dict__.get("_input_version")
        self.__dict__["_input_version"] = version
        if seen is not None and version != seen and self._map_clock()[0] > 0:
            # What was learned is of a map of the input that no longer exists.
            self.reset_running_stats()
            self.__dict__["_map_version"] = self.__dict__.get("_map_version", 0) + 1
            self.__dict__["_map_reference"] = None  # taken at the next check

    def _check_map(self) -> None:
        """Publish a new version once the output span has drifted past the tolerance;
        settle once it has stopped moving (:mod:`torch_incsfa.lineage`)."""
        tolerance, settle = self.map_tolerance, self.settle_tolerance
        if tolerance is None and settle is None:
            return
        seen, period = self._map_clock()
        tick = seen // max(period, 1)
        if tick == self.__dict__.get("_map_tick"):
            return
        self.__dict__["_map_tick"] = tick
        # One batched computation for all the maps: one layer, or the fields of a
        # ReceptiveFields, all built alike (the same shapes).
        maps = lineage.output_maps(self)
        if maps is None:
            return
        weight, basis, covariance = maps
        weight = weight.detach().clone()  # kept as the previous check's (and a reference)

        def drift_from(old: Tensor) -> float:
            moved = lineage.subspace_drift(weight, old.to(weight.device), basis, covariance)
            return float(moved.mean())

        previous = self.__dict__.get("_map_previous")
        self.__dict__["_map_previous"] = (seen, weight)
        if tolerance is not None:
            reference = self.__dict__.get("_map_reference")
            if reference is None or reference.shape != weight.shape:
                self.__dict__["_map_reference"] = weight
            elif drift_from(reference) > tolerance:
                self.__dict__["_map_version"] = self.__dict__.get("_map_version", 0) + 1
                self.__dict__["_map_reference"] = weight
        calm = (
            settle is not None
            and previous is not None
            and seen > previous[0] >= period  # two maps solved from statistics
            and previous[1].shape == weight.shape
            and drift_from(previous[1]) * 1000 / (seen - previous[0]) < settle
        )
        self.__dict__["_calm"] = calm
        if (
            calm
            and seen >= self._settle_minimum()
            and self.__dict__.get("_consumed", False)
            and not self.__dict__.get("_stacked", False)  # its input stays as it is
        ):
            # No version of its own: a top that learned from the calm map keeps it.
            self.__dict__["_settled"] = True

    def _settle_minimum(self) -> int:
        """Samples the layer learns before it may settle: ``settle_after``, and at least
        :data:`~torch_incsfa.lineage.SETTLE_AFTER_PER_INPUT` per input of one of its maps
        (a field's pixels for a :class:`~torch_incsfa.ReceptiveFields`)."""
        return max(self.settle_after, int(lineage.SETTLE_AFTER_PER_INPUT * self._map_inputs()))

    def _map_inputs(self) -> int:
        """The inputs of one of the maps that make the layer's output."""
        return int(getattr(self, "in_features", 0))

    def _publish(self, y: Tensor, x: object, learned: bool | None = None) -> Tensor:
        """``y`` carrying the version of the map that made it from ``x``; ``learned``:
        whether the layer learned in making it (``None``: in training mode)."""
        learned = self.training if learned is None else learned
        version = (self.__dict__.get("_map_version", 0), lineage.version_of(x))
        may_settle = self.training and self.settle_tolerance is not None
        waiting = (learned and may_settle) or lineage.waiting_of(x)
        moving = (may_settle and self.__dict__.get("_moving_before", True)) or lineage.moving_of(x)
        makers = (weakref.ref(self), *lineage.makers_of(x))
        return lineage.tag(y, version, learning=learned or lineage.learning_of(x),
                           waiting=waiting, makers=makers, moving=moving)  # fmt: skip

    def __prepare_scriptable__(self) -> StatefulLayer:
        # torch.jit.script calls this first: say so plainly instead of a TorchScript
        # overload error from deep inside the learning code.
        raise RuntimeError(
            f"{type(self).__name__}: torch.jit.script is not supported (learning runs "
            "data-dependent Python and a compiled C++ loop). For deployment, use the "
            "eval-mode map as it is, or torch.export / torch.compile on the eval-mode "
            "module (a linear map of the input; the state is in its buffers)"
        )

    def _hyperparameters(self) -> str:
        return self.extra_repr()

    def _memo(self, name: str, key: tuple, build: Callable[[], Any]) -> Any:
        """``build()``, kept while ``key`` (everything it is built from) stays equal.
        The layers read their records on every learning call, and they are called
        sample by sample (``python -m benchmarks.versus --rev REV --per-call`` measures
        that rate)."""
        memo = self.__dict__.get("_memos")
        if memo is None:
            memo = self.__dict__["_memos"] = {}
        hit = memo.get(name)
        if hit is not None and hit[0] == key:
            return hit[1]
        value = build()
        memo[name] = (key, value)
        return value

    @property
    def _stats_dtype(self) -> torch.dtype:
        return self._reference_buffer().dtype

    @property
    def _device(self) -> torch.device:
        return self._reference_buffer().device

    def _reference_buffer(self) -> Tensor:
        return next(b for b in self.buffers() if b.is_floating_point())

    _moment_buffers: tuple[str, ...] = ()
    """Buffers held in :func:`~torch_incsfa.subspace.moments_dtype` whatever the layer's
    dtype (the ``K x K`` subspace statistics): ``.to(dtype)``, ``.float()`` and the like
    move them to the new device and leave their dtype alone."""

    def _apply(self, fn: Any, recurse: bool = True) -> StatefulLayer:
        # The moments are converted apart, from the original: a float32 round trip would
        # round them.
        moments = [(module, name, module._buffers[name]) for module in self.modules()
                   if isinstance(module, StatefulLayer) for name in module._moment_buffers
                   if module._buffers.get(name) is not None]  # fmt: skip
        for module, name, _ in moments:
            module._buffers[name] = None  # nn.Module._apply skips it

        def keep_precision(t: Tensor) -> Tensor:
            # Upcast from the original, not from fn's half-precision result: a round trip
            # through float16 would round every statistic (and overflow above 65504).
            out = fn(t)
            if is_reduced_precision(out.dtype) and not is_reduced_precision(t.dtype):
                return t.to(device=out.device, dtype=torch.float32)
            return out

        try:
            super()._apply(keep_precision, recurse)
        finally:
            for module, name, buf in moments:
                module._buffers[name] = buf
        for module in self.modules():
            for name, buf in module._buffers.items():
                if buf is not None and is_reduced_precision(buf.dtype):
                    module._buffers[name] = buf.float()
        for module, name, buf in moments:
            device = fn(buf[:0]).device  # where fn moves tensors, on an empty view
            module._buffers[name] = buf.to(device=device, dtype=moments_dtype(device))
        return self

    # --- checkpoints ------------------------------------------------------------------
    # One check per load_state_dict call: the top-most StatefulLayer of the load (the
    # first of its subtree that torch reaches; children load after their parent) migrates
    # and validates its whole subtree before any buffer of it is overwritten, with the
    # caller's strict flag; the layers nested in it only copy their buffers.
    _version = _checkpoint.VERSION
    """Checkpoint format (recorded by ``state_dict`` in ``_metadata``); older ones are
    migrated on load, see :mod:`torch_incsfa._checkpoint`."""
    _added_in_version_2: tuple[str, ...] = ()

    def _upgrade_checkpoint(self, state_dict: dict[str, Any], prefix: str, metadata: Any) -> None:
        """Migrate the entries of this subtree's layers, each from the format version its
        metadata records, to the current one (:data:`torch_incsfa._checkpoint.MIGRATIONS`).
        Without metadata (e.g. a plain ``dict`` copy of a state dict) the checkpoint is
        judged to be of the current format."""
        if metadata is None:
            return
        for path, module in self.named_modules():
            if isinstance(module, StatefulLayer):
                key = prefix + path if path else prefix[:-1]
                version = _checkpoint.recorded_version(metadata, key)
                _checkpoint.migrate(module, state_dict, f"{key}." if key else "", version)

    def _is_topmost(self, root: nn.Module, prefix: str) -> bool:
        """Whether no module between ``root`` (of the load) and this layer, at ``prefix``,
        is a StatefulLayer (which would have checked this one already)."""
        module: nn.Module | None = root
        for name in prefix.split(".")[:-1]:
            if isinstance(module, StatefulLayer):
                return False
            module = module._modules.get(name)
            if module is None:  # not a load we understand: check here
                return True
        return True

    def _load_from_state_dict(
        self,
        state_dict: dict[str, Any],
        prefix: str,
        local_metadata: dict[str, Any],
        strict: bool,
        missing_keys: list[str],
        unexpected_keys: list[str],
        error_msgs: list[str],
    ) -> None:
        call = _checkpoint.enclosing_load()
        if call is None:  # called on its own, not by load_state_dict: trust what it says
            metadata = getattr(state_dict, "_metadata", None)
            self._upgrade_checkpoint(state_dict, prefix, metadata)
            self._check_checkpoint(state_dict, prefix, strict)
        elif self._is_topmost(call.root, prefix):
            self._upgrade_checkpoint(state_dict, prefix, call.metadata)
            self._check_checkpoint(state_dict, prefix, call.strict)
        self._fit_to_checkpoint(state_dict, prefix)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        # The loaded map is the reference from here on, and the input's version is taken
        # afresh: loading never restarts a layer (torch_incsfa.lineage).
        self.__dict__.pop("_map_reference", None)
        self.__dict__.pop("_input_version", None)
        self._unsettle()

    def _fit_to_checkpoint(self, state_dict: dict[str, Any], prefix: str) -> None:
        """Resize this layer's buffers to a (checked) checkpoint's, for buffers whose shape
        may differ (see :meth:`_checkpoint_shape_ok`); nothing by default."""

    def _persistent_buffers(self) -> list[tuple[str, Tensor, StatefulLayer, str]]:
        """``(name, buffer, owning layer, name in the owner)`` of every buffer that goes
        into ``state_dict``. The owner judges a shape: a container of layers (e.g.
        :class:`~torch_incsfa.ReceptiveFields`) checks its children's buffers with their
        rules, not its own."""
        out = []
        for path, module in self.named_modules():
            owner = module if isinstance(module, StatefulLayer) else self
            skip = module._non_persistent_buffers_set
            for local, buf in module._buffers.items():
                if buf is not None and local not in skip:
                    out.append((f"{path}.{local}" if path else local, buf, owner, local))
        return out

    def _checkpoint_shape_ok(self, name: str, value: Tensor, buf: Tensor) -> bool:
        """Whether a checkpoint tensor fits buffer ``name`` (a layer may accept several
        shapes, and then resizes the buffer before loading)."""
        return value.shape == buf.shape

    def _check_checkpoint(self, state_dict: dict[str, Any], prefix: str, strict: bool) -> None:
        """Refuse a checkpoint that does not fit this layer and the layers nested in it:
        one pass over every buffer of the subtree (shape by its owner's rules, finiteness,
        dtype kind, counts >= 0), each nested layer's own rules across its buffers
        (:meth:`_check_checkpoint_rules`), and with ``strict`` missing and unexpected keys.
        Runs once per load, before anything is copied, so a refused load changes nothing."""
        layer = type(self).__name__
        for name, buf, owner, local in self._persistent_buffers():
            key = prefix + name
            if key not in state_dict:
                if strict:
                    raise RuntimeError(
                        f"{layer}: checkpoint does not match this layer: missing buffer "
                        f"'{key}' (layer: {self._hyperparameters()})"
                    )
                continue
            value = state_dict[key]
            if not isinstance(value, Tensor):
                raise RuntimeError(
                    f"{layer}: checkpoint entry '{key}' is a {type(value).__name__}, "
                    "expected a tensor"
                )
            if not owner._checkpoint_shape_ok(local, value, buf):
                raise RuntimeError(
                    f"{layer}: checkpoint does not match this layer: buffer '{key}' has shape "
                    f"{tuple(value.shape)} in the checkpoint but {tuple(buf.shape)} here "
                    f"(layer: {self._hyperparameters()})"
                )
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise RuntimeError(f"{layer}: checkpoint buffer '{key}' holds NaN or inf values")
            if value.is_floating_point() != buf.is_floating_point() or (
                (value.dtype == torch.bool) != (buf.dtype == torch.bool)
            ):
                # A float copied into a count would be truncated, a count into a float
                # statistic is not one: the checkpoint is not this layer's.
                raise RuntimeError(
                    f"{layer}: checkpoint buffer '{key}' has dtype {value.dtype}, expected "
                    f"{buf.dtype}-like (layer: {self._hyperparameters()})"
                )
            if not value.is_floating_point() and value.dtype != torch.bool and value.numel():
                if bool((value < 0).any()):
                    raise RuntimeError(
                        f"{layer}: checkpoint buffer '{key}' holds a negative count "
                        f"({int(value.min())}); counts of samples are >= 0"
                    )
        for path, module in self.named_modules():
            if isinstance(module, StatefulLayer):
                module._check_checkpoint_rules(state_dict, f"{prefix}{path}." if path else prefix)
        if strict:
            # nn.Module reports unexpected keys only after copying every other entry.
            expected = self.state_dict(prefix=prefix, keep_vars=True).keys()
            unexpected = [k for k in state_dict if k.startswith(prefix) and k not in expected]
            if unexpected:
                raise RuntimeError(
                    f"{layer}: checkpoint does not match this layer: unexpected key(s) "
                    f"{unexpected} (layer: {self._hyperparameters()})"
                )

    def _check_checkpoint_rules(self, state_dict: dict[str, Any], prefix: str) -> None:
        """This layer's own rules across its checkpoint entries (``prefix + name``), beyond
        what each buffer alone must satisfy; raise ``RuntimeError`` naming the buffer.
        Called by the top-most layer's :meth:`_check_checkpoint`; nothing by default."""
