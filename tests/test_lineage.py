"""Versions of the output map (torch_incsfa.lineage): a stack that trains all at once.

The drift measure against closed forms, a layer that publishes a new version when its
map moves (and not when it has settled), a layer that restarts when its input's version
changes (and equals a fresh layer fed the same samples afterwards), the guard (a
rejected call restarts nothing and keeps every field's forgetting), checkpoints (loading
never restarts), the versions travelling through nn.Sequential, ReceptiveFields and
QuadraticExpansion, settling (bottom up; a stack's top learning from calm maps before
they settle, a read layer waiting for a settled input; the minimum per input) and the
end of a stream (solve_stack_, ReceptiveFields.solve_).
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from torch_incsfa import (
    CCIPCA,
    NO_AMNESIA,
    Amnesia,
    IncSFA,
    QuadraticExpansion,
    ReceptiveFields,
    lineage,
)
from torch_incsfa.amnesic import amnesic_weights


def _mixed_stream(steps: int, seed: int, dim: int = 6, mixing: torch.Tensor | None = None):
    """Slowly varying sources (random walks kept bounded) through a fixed random mixing."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(steps, dtype=torch.float32)[:, None]
    freqs = torch.linspace(0.002, 0.05, dim)[None, :]
    sources = torch.sin(t * freqs + torch.rand(dim, generator=g)) + 0.05 * torch.randn(
        steps, dim, generator=g
    )
    if mixing is None:
        mixing = torch.randn(dim, dim, generator=g)
    return sources @ mixing.T


# --- the drift measure --------------------------------------------------------------------
def test_drift_is_zero_for_any_invertible_change_inside_the_span():
    g = torch.Generator().manual_seed(0)
    reference = torch.randn(3, 8, generator=g, dtype=torch.float64)
    mixing = torch.randn(3, 3, generator=g, dtype=torch.float64)  # invertible (a.s.)
    basis = torch.linalg.qr(torch.randn(8, 5, generator=g, dtype=torch.float64))[0].T
    factor = torch.randn(5, 5, generator=g, dtype=torch.float64)
    covariance = factor @ factor.T + 0.1 * torch.eye(5, dtype=torch.float64)
    weight = mixing @ reference
    for changed in (weight, -weight):
        drift = float(lineage.subspace_drift(changed, reference, basis, covariance))
        assert drift == pytest.approx(0, abs=1e-10)


@pytest.mark.parametrize("angle", [0.1, 0.7, math.pi / 2])
def test_drift_of_one_output_turned_out_of_the_span(angle):
    # Identity covariance: outputs e1, e2 against e1, cos a e2 + sin a e3; the canonical
    # correlations are 1 and cos a, so the drift is 1 - (1 + cos^2 a) / 2 = sin^2 a / 2.
    eye = torch.eye(4, dtype=torch.float64)
    reference = eye[:2]
    weight = torch.stack([eye[0], math.cos(angle) * eye[1] + math.sin(angle) * eye[2]])
    drift = float(lineage.subspace_drift(weight, reference, eye, eye))
    assert drift == pytest.approx(math.sin(angle) ** 2 / 2, abs=1e-12)


def test_a_map_that_has_learned_nothing_is_as_far_as_can_be():
    eye = torch.eye(4, dtype=torch.float64)
    assert float(lineage.subspace_drift(torch.zeros(2, 4), eye[:2], eye, eye)) == pytest.approx(1.0)
    assert float(lineage.subspace_drift(eye[:2], torch.zeros(2, 4), eye, eye)) == pytest.approx(1.0)


def test_drift_of_a_batch_is_the_drift_of_each():
    g = torch.Generator().manual_seed(1)
    weight, reference = (torch.randn(5, 3, 8, generator=g, dtype=torch.float64) for _ in "ab")
    basis = torch.linalg.qr(torch.randn(5, 8, 6, generator=g, dtype=torch.float64))[0]
    basis = basis.transpose(-1, -2)  # (5, 6, 8) orthonormal rows
    factor = torch.randn(5, 6, 6, generator=g, dtype=torch.float64)
    covariance = factor @ factor.transpose(-1, -2)
    batched = lineage.subspace_drift(weight, reference, basis, covariance)
    one_by_one = torch.stack([lineage.subspace_drift(*parts) for parts in
                              zip(weight, reference, basis, covariance, strict=True)])  # fmt: skip
    torch.testing.assert_close(batched, one_by_one, rtol=0, atol=1e-12)
    assert bool((batched > 0).all() and (batched < 1).all())


def test_outputs_zero_in_both_maps_do_not_count():
    # A rank-deficient input: the third output is zero in both maps (it reads a direction
    # of no variance); the other two are the same span.
    eye = torch.eye(4, dtype=torch.float64)
    covariance = torch.diag(torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=torch.float64))
    reference = torch.stack([eye[0], eye[1], eye[3]])
    weight = torch.stack([eye[0] + eye[1], eye[1], 2 * eye[3]])
    assert float(lineage.subspace_drift(weight, reference, eye, covariance)) == pytest.approx(
        0, abs=1e-12
    )
    zero = torch.zeros(3, 4, dtype=torch.float64)
    assert float(lineage.subspace_drift(zero, zero, eye, covariance)) == 0.0


# --- publishing -----------------------------------------------------------------------
def test_a_layer_publishes_while_it_moves_and_stops_once_settled():
    x = _mixed_stream(24_000, seed=1)
    layer = IncSFA(6, 3, whitening_dim=6)
    versions = []
    for chunk in x.split(500):
        versions.append(lineage.version_of(layer(chunk))[0])
    assert versions[0] == 0
    assert versions[-1] >= 1  # it moved while young
    assert versions[-1] == versions[len(versions) // 2]  # and not in the second half
    # A new mixing is a new map of the same inputs' sources: the layer moves again.
    moved = _mixed_stream(6_000, seed=2)
    for chunk in moved.split(500):
        version = lineage.version_of(layer(chunk))[0]
    assert version > versions[-1]


def test_no_tolerance_no_new_version():
    layer = IncSFA(6, 3, whitening_dim=6)
    layer.map_tolerance = None
    for chunk in _mixed_stream(4_000, seed=1).split(500):
        assert lineage.version_of(layer(chunk)) == (0, None)


# --- following ------------------------------------------------------------------------
def _tagged(x: torch.Tensor, version, learning: bool = True) -> torch.Tensor:
    """``x`` as a layer's output (one that learned while making it, by default)."""
    return lineage.tag(x.clone(), version, learning)


@pytest.mark.parametrize("make", [
    lambda: IncSFA(6, 3, whitening_dim=5),
    lambda: CCIPCA(6, 4),
], ids=["IncSFA", "CCIPCA"])  # fmt: skip
def test_a_new_input_version_restarts_the_layer(make):
    first, second = _mixed_stream(3_000, seed=3).split(1_500)
    layer = make()
    layer(_tagged(first, 0))
    layer(_tagged(second[:10], 0))  # the same version: learning goes on
    assert int(layer.state_dict()["n_samples" if isinstance(layer, CCIPCA) else
                                   "whitening.n_samples"]) == 1_510  # fmt: skip
    torch.manual_seed(7)
    layer(_tagged(second, 1))
    torch.manual_seed(7)  # the restart draws what a new layer draws
    fresh = make()
    fresh(_tagged(second, 0))  # learning from a layer too (IncSFA's amnesia follows that)
    for key, value in fresh.state_dict().items():
        torch.testing.assert_close(layer.state_dict()[key], value, rtol=0, atol=0, msg=key)


def test_raw_inputs_and_the_first_version_restart_nothing():
    x = _mixed_stream(2_000, seed=4)
    layer = IncSFA(6, 3, whitening_dim=5)
    layer(x[:1_000])
    layer(_tagged(x[1_000:1_500], 5))  # first version seen
    layer(x[1_500:])  # raw again
    assert int(layer.whitening.n_samples) == 2_000


def test_a_rejected_call_restarts_nothing():
    x = _mixed_stream(2_000, seed=5)
    layer = IncSFA(6, 3, whitening_dim=5)
    layer(_tagged(x[:1_000], 0))
    before = {k: v.clone() for k, v in layer.state_dict().items()}
    bad = x[1_000:1_100].clone()
    bad[50, 2] = float("nan")
    with pytest.raises(ValueError, match=r"NaN|finite"):
        layer(_tagged(bad, 1))
    for key, value in layer.state_dict().items():
        assert torch.equal(value, before[key]), key  # nothing was computed: bit-identical
    layer(_tagged(x[1_000:1_100], 1))  # the version it refused is still new
    assert int(layer.whitening.n_samples) == 100


# --- forgetting -------------------------------------------------------------------------
def test_an_infinite_r_keeps_l_at_c_and_stacks_forget_as_ccipca():
    n = torch.tensor([10.0, 260.0, 500.0, 60_000.0], dtype=torch.float64)
    w_old, w_new = amnesic_weights(n, Amnesia(20.0, 500.0, 2.0, math.inf))
    ell = n * w_new - 1  # w_new = (1 + l) / n
    torch.testing.assert_close(ell, torch.tensor([0.0, 1.0, 2.0, 2.0], dtype=torch.float64))
    torch.testing.assert_close(w_old + w_new, torch.ones(4, dtype=torch.float64))
    assert lineage.STACKED_AMNESIA == Amnesia() == CCIPCA(4, 2).amnesia


def test_amnesia_none_forgets_only_a_learning_layers_outputs():
    x = _mixed_stream(2_000, seed=6)
    torch.manual_seed(0)
    stacked = IncSFA(6, 3, whitening_dim=5)
    raw = IncSFA(6, 3, whitening_dim=5)
    assert stacked.amnesia == raw.amnesia == NO_AMNESIA
    raw(x)
    assert raw.amnesia == NO_AMNESIA
    stacked(_tagged(x, 0))
    assert stacked.amnesia == lineage.STACKED_AMNESIA
    # It learned exactly as a layer told to forget so.
    torch.manual_seed(0)  # the draws the stacked layer was built with
    chosen = IncSFA(6, 3, whitening_dim=5, amnesia=lineage.STACKED_AMNESIA)
    chosen(x)
    for key, value in chosen.state_dict().items():
        torch.testing.assert_close(stacked.state_dict()[key], value, rtol=0, atol=0, msg=key)
    assert not torch.equal(raw.weight, stacked.weight)
    # An explicit choice holds in a stack; None gives the choice back.
    plain = IncSFA(6, 3, whitening_dim=5, amnesia=NO_AMNESIA)
    plain(_tagged(x, 0))
    assert plain.amnesia == NO_AMNESIA
    plain.amnesia = None
    assert plain.amnesia == lineage.STACKED_AMNESIA  # its last input came from a layer
    # A frozen layer's outputs: it goes on forgetting until it holds twice the 2,000
    # samples it held when its input stopped learning, then averages plainly.
    stacked(_tagged(x[:10], 0, learning=False))
    assert stacked.amnesia == lineage.STACKED_AMNESIA
    stacked(_tagged(_mixed_stream(1_990, seed=7), 0, learning=False))
    assert stacked.amnesia == lineage.STACKED_AMNESIA  # 3,990 held at the call's start
    stacked(_tagged(x[:10], 0, learning=False))
    assert int(stacked.whitening.n_samples) == 4_010 and stacked.amnesia == NO_AMNESIA
    stacked(_tagged(x[:10], 0))  # a learning input again: forgetting again
    assert stacked.amnesia == lineage.STACKED_AMNESIA
    stacked.reset_running_stats()
    stacked(_tagged(x[:10], 0, learning=False))
    assert stacked.amnesia == NO_AMNESIA  # a restart holds nothing of a moving input


def test_a_stack_tells_whether_its_layers_learned():
    stack = _stack(settle=False)
    y = stack[1](stack[0](_images(200, seed=3)))
    assert lineage.learning_of(y) and stack[2].amnesia == NO_AMNESIA
    stack[2](y)
    assert stack[2].amnesia == lineage.STACKED_AMNESIA
    stack[0].eval()  # the fields frozen: the top forgets until it holds 400 samples
    y = stack[1](stack[0](_images(200, seed=4)))
    assert not lineage.learning_of(y)
    stack[2](y)
    assert stack[2].amnesia == lineage.STACKED_AMNESIA
    stack[2](stack[1](stack[0](_images(200, seed=5))))
    assert stack[2].amnesia == NO_AMNESIA  # then back to plain averages
    assert not lineage.learning_of(_images(5, seed=5))


def test_fields_in_a_stack_forget_too():
    fields = ReceptiveFields(IncSFA, image_size=8, field_size=4, stride=4, out_features=2,
                             whitening_dim=4)  # fmt: skip
    fields(_tagged(_images(300, seed=1), 0))
    assert {layer.amnesia for layer in fields.layers} == {lineage.STACKED_AMNESIA}
    fields(_images(300, seed=2))  # forgetting until each field holds 600 samples
    assert {layer.amnesia for layer in fields.layers} == {lineage.STACKED_AMNESIA}
    fields(_images(300, seed=3))
    assert {layer.amnesia for layer in fields.layers} == {NO_AMNESIA}


def test_a_call_refused_inside_the_guard_keeps_the_amnesia(monkeypatch):
    layer = IncSFA(6, 3, whitening_dim=5)
    layer(_mixed_stream(500, seed=7))

    def refuse(*args, **kwargs):
        raise RuntimeError("refused")

    monkeypatch.setattr(layer, "_learn_checked", refuse)
    with pytest.raises(RuntimeError, match="refused"):
        layer(_tagged(_mixed_stream(100, seed=8), 0))
    assert layer.amnesia == NO_AMNESIA


# --- stacks -----------------------------------------------------------------------------
def _images(steps: int, seed: int) -> torch.Tensor:
    """A blob walking on a ring, rendered on 8 x 8 pixels, plus a little noise."""
    g = torch.Generator().manual_seed(seed)
    position = torch.randint(-1, 2, (steps,), generator=g).cumsum(0) % 16
    angle = position.float() * (2 * math.pi / 16)
    rows, cols = torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="ij")
    centre_r, centre_c = 3.5 + 2.5 * torch.sin(angle), 3.5 + 2.5 * torch.cos(angle)
    squared = (rows - centre_r[:, None, None]) ** 2 + (cols - centre_c[:, None, None]) ** 2
    blob = torch.exp(-squared / 2)
    return (blob + 0.05 * torch.randn(steps, 8, 8, generator=g)).reshape(steps, 64)


def _stack(settle: bool = True) -> nn.Sequential:
    """Fields, an expansion and a top; ``settle=False``: the fields never settle and the
    top never waits for them (it follows their versions, learning all along)."""
    fields = ReceptiveFields(IncSFA, image_size=8, field_size=4, stride=4, out_features=2,
                             whitening_dim=4)  # fmt: skip
    if not settle:
        fields.settle_tolerance = None
    fields.settle_after = 0  # the blob's fields settle within a few thousand samples
    n = fields.out_features
    top = IncSFA(QuadraticExpansion.out_features_for(n), 3, whitening_dim=10)
    return nn.Sequential(fields, QuadraticExpansion(n), top)


def _version(module: nn.Module, x: torch.Tensor):
    """The version ``module`` gives its output, read in eval mode (nothing learns)."""
    module.eval()
    try:
        return lineage.version_of(module(x))
    finally:
        module.train()


def test_versions_travel_up_a_stack_and_the_top_restarts_when_the_fields_move():
    torch.manual_seed(0)
    stack = _stack(settle=False)
    fields, expand, top = stack
    x = _images(6_000, seed=6)
    for chunk in x.split(200):
        y = stack(chunk)
    # (the top's own, (the fields' own, None: raw pixels)), through the expansion.
    fields_version = _version(fields, x[:1])
    top_own = _version(top, torch.zeros(1, top.in_features))[0]
    assert lineage.version_of(y) == (top_own, fields_version)
    assert lineage.version_of(expand(lineage.tag(x[:1, :8].clone(), "v"))) == "v"
    learned = int(top.whitening.n_samples)
    # Another scene moves the fields' maps (re-learning the same one would not): the
    # top starts again.
    shuffled = x[:, torch.randperm(64, generator=torch.Generator().manual_seed(0))]
    for chunk in shuffled.split(200):
        stack(chunk)
    assert _version(fields, x[:1])[0] > fields_version[0]
    assert int(top.whitening.n_samples) < learned + 6_000


def test_loading_a_checkpoint_never_restarts():
    torch.manual_seed(0)
    stack = _stack(settle=False)
    x = _images(6_000, seed=7)
    for chunk in x[:4_000].split(200):
        stack(chunk)
    state = stack.state_dict()
    loaded = _stack(settle=False)
    loaded.load_state_dict(state)
    loaded[2].map_tolerance = None  # its fields cannot move it, whatever they do
    top = loaded[2]
    before = int(top.whitening.n_samples)
    loaded(x[4_000:4_100])
    assert int(top.whitening.n_samples) == before + 100
    # The same for the layers that can restart: the fields' loaded map is the
    # reference, the version the top saw is taken afresh.
    again = _stack(settle=False)
    again.load_state_dict(state)
    again(x[4_000:4_100])
    assert int(again[2].whitening.n_samples) == before + 100


def test_output_maps_are_what_the_versions_compare():
    """One row per map: an IncSFA's own, a ReceptiveFields' fields; the drift of a map from
    itself is 0, from an earlier map what the versions measure (the layer bumps once it
    passes the tolerance)."""
    x = _mixed_stream(4_000, seed=3)
    layer = IncSFA(6, 3, whitening_dim=6)
    layer(x[:1_000])
    weight, basis, covariance = lineage.output_maps(layer)
    assert weight.shape == (1, 3, 6) and torch.equal(weight[0], layer.weight)
    assert basis.shape[0] == covariance.shape[0] == 1
    assert float(lineage.subspace_drift(weight, weight, basis, covariance).max()) < 1e-6
    fields = ReceptiveFields(IncSFA, image_size=4, field_size=2, stride=2, out_features=2,
                             whitening_dim=4)  # fmt: skip
    fields(torch.randn(300, 16, generator=torch.Generator().manual_seed(0)))
    weight, basis, covariance = lineage.output_maps(fields)
    assert weight.shape == (4, 2, 4)
    assert torch.equal(weight[3], fields.layers[3].weight)
    assert basis.shape[:2] == covariance.shape[:2] and covariance.shape[0] == 4


# --- settling -----------------------------------------------------------------------------
def test_a_stack_settles_bottom_up_and_the_top_learns_only_from_settled_fields():
    torch.manual_seed(0)
    stack = _stack()
    fields, _, top = stack
    x = _images(8_000, seed=8)
    settled_after = None
    for i, chunk in enumerate(x.split(200)):
        before = fields.settled
        y = stack(chunk)
        if not before:
            # the fields learn (or settle in this call): the top waits, learns nothing
            assert int(top.whitening.n_samples) == 0
            assert lineage.waiting_of(y)
        if fields.settled and settled_after is None:
            settled_after = i + 1
    assert settled_after is not None and settled_after < 20  # the blob is learned quickly
    learned = int(fields.layers[0].whitening.n_samples)
    assert learned == 200 * settled_after  # nothing learned since
    # The top learned from every chunk after the one in which the fields settled.
    assert int(top.whitening.n_samples) == 8_000 - 200 * settled_after
    assert not fields.layers[0].settled  # the container settles, not its fields' layers
    # Settled, the fields map as in eval mode.
    fields.eval()
    frozen = fields(x[:50])
    fields.train()
    torch.testing.assert_close(fields(x[:50]), frozen, rtol=0, atol=0)


def test_a_layer_nothing_learns_from_never_settles():
    layer = IncSFA(6, 3, whitening_dim=6)
    for chunk in _mixed_stream(12_000, seed=1).split(500):
        y = layer(chunk)
    assert not layer.settled and int(layer.whitening.n_samples) == 12_000
    assert lineage.waiting_of(y)  # a layer reading it would wait
    layer.eval()
    assert not lineage.waiting_of(layer(_mixed_stream(10, seed=2)))  # a frozen map


def test_a_settled_layer_learns_again_after_a_reset_or_a_load():
    torch.manual_seed(0)
    stack = _stack()
    fields = stack[0]
    for chunk in _images(8_000, seed=8).split(200):
        stack(chunk)
    assert fields.settled
    state = fields.state_dict()
    fields.load_state_dict(state)
    assert not fields.settled  # loading: settling starts over
    for chunk in _images(8_000, seed=9).split(200):
        stack(chunk)
    assert fields.settled
    fields.reset_running_stats()
    assert not fields.settled
    stack(_images(200, seed=10))
    assert int(fields.layers[0].whitening.n_samples) == 200  # it learns again


def test_a_layer_learns_settle_after_samples_before_it_may_settle():
    """Calm from a few thousand samples on, the blob's fields settle at their first calm
    check after ``settle_after`` samples. The top learns from their first calm map on
    (it follows their versions, forgetting), and their settling restarts nothing: it
    keeps every sample since."""
    assert lineage.SETTLE_AFTER == 10_000 == ReceptiveFields.settle_after
    torch.manual_seed(0)
    stack = _stack()
    fields, _, top = stack
    fields.settle_after = lineage.SETTLE_AFTER
    started = settled_at = None
    for i, chunk in enumerate(_images(16_000, seed=8).split(200)):
        before = int(top.whitening.n_samples)
        y = fields(chunk)
        calm = not lineage.moving_of(y)  # the map that made the chunk's outputs
        top(stack[1](y))
        learned = int(top.whitening.n_samples) - before
        assert learned in (0, 200) or int(top.whitening.n_samples) == 200  # or a restart
        if learned and started is None:
            started = i
        assert learned == 0 or calm  # it learns only from a calm map
        if fields.settled and settled_at is None:
            settled_at = i
            held = int(top.whitening.n_samples)
    learned = int(fields.layers[0].whitening.n_samples)
    assert fields.settled and 10_000 <= learned < 11_000
    assert started is not None and started < settled_at  # it did not wait for settling
    # No restart at or after settling: every sample since is in the top's statistics.
    assert int(top.whitening.n_samples) == held + 200 * (80 - 1 - settled_at)


def test_a_layer_read_by_a_learning_layer_waits_for_its_input_to_settle():
    """Three stages: the middle stage, read by the top, learns nothing until the fields
    have settled (it settles from a fixed input in its turn), even while they are calm;
    the top learns from the middle stage once its map is calm."""
    torch.manual_seed(0)
    fields = ReceptiveFields(IncSFA, image_size=8, field_size=4, stride=4, out_features=2,
                             whitening_dim=4)  # fmt: skip
    fields.settle_after = 3_000
    middle = IncSFA(QuadraticExpansion.out_features_for(8), 4, whitening_dim=10)
    middle.settle_after = 2_000
    top = IncSFA(QuadraticExpansion.out_features_for(4), 2, whitening_dim=8)
    stack = nn.Sequential(fields, QuadraticExpansion(8), middle, QuadraticExpansion(4), top)
    calm_unsettled = 0
    for chunk in _images(12_000, seed=8).split(200):
        fields_settled, middle_n = fields.settled, int(middle.whitening.n_samples)
        calm = fields.__dict__.get("_calm", False)
        top_n = int(top.whitening.n_samples)
        y = stack[:3](chunk)
        top(stack[3](y))
        if not fields_settled:
            assert int(middle.whitening.n_samples) == middle_n == 0
            calm_unsettled += calm
        if int(top.whitening.n_samples) > top_n:
            assert not lineage.moving_of(y)  # the top learns from a calm middle stage
    assert calm_unsettled > 0  # the fields were calm before they settled: it waited
    assert fields.settled and middle.settled and int(top.whitening.n_samples) > 0


def test_settle_after_grows_with_the_inputs_of_a_map(monkeypatch):
    """A field of 64 pixels may settle only after 12.5 x 64 = 800 samples, a field of 16
    after 200, whatever ``settle_after`` below that."""
    assert lineage.SETTLE_AFTER_PER_INPUT == 12.5

    def settles_after(field: int) -> int:
        torch.manual_seed(0)
        fields = ReceptiveFields(IncSFA, image_size=8, field_size=field, stride=field,
                                 out_features=2, whitening_dim=4)  # fmt: skip
        fields.settle_after = 0
        n = QuadraticExpansion.out_features_for(fields.out_features)
        stack = nn.Sequential(fields, QuadraticExpansion(fields.out_features),
                              IncSFA(n, 2, whitening_dim=min(n, 6)))  # fmt: skip
        for chunk in _images(6_000, seed=8).split(50):
            stack(chunk)
            if fields.settled:
                return int(fields.layers[0].whitening.n_samples)
        raise AssertionError("the fields never settled")

    fields_of_64 = settles_after(8)
    assert fields_of_64 >= 800
    assert settles_after(4) >= 200
    monkeypatch.setattr(lineage, "SETTLE_AFTER_PER_INPUT", 25.0)
    later = settles_after(8)
    assert later >= 1_600 and later > fields_of_64  # calm before: the minimum held it
    monkeypatch.setattr(lineage, "SETTLE_AFTER_PER_INPUT", 100.0)
    assert settles_after(4) >= 1_600


def test_a_stack_output_pickles_and_saves_without_its_makers(tmp_path):
    """The makers (weak references) ride beside the tensor, not on it: a layer's output
    pickles and saves (a worker process returning features, torch.save), keeps its
    version, and a loaded copy names no makers."""
    import pickle

    stack = _stack()
    y = stack(_images(300, seed=1))
    assert lineage.makers_of(y)  # the top, the expansion's fields ...
    copy = pickle.loads(pickle.dumps(y))
    torch.testing.assert_close(copy, y, rtol=0, atol=0)
    assert lineage.version_of(copy) == lineage.version_of(y) and lineage.makers_of(copy) == ()
    torch.save(y, tmp_path / "y.pt")
    loaded = torch.load(tmp_path / "y.pt", weights_only=True)
    torch.testing.assert_close(loaded, y, rtol=0, atol=0)
    key = id(y)
    del y, copy
    import gc

    gc.collect()
    assert key not in lineage._MAKERS or lineage._MAKERS[key][0]() is not None  # dropped


def test_drift_of_a_map_from_itself_is_exactly_zero():
    """Identical maps are 0 exactly (a frozen layer's drift), not the rounding of the
    pseudo-inverses; a map that moved by a rounding's worth is not."""
    g = torch.Generator().manual_seed(0)
    weight = torch.randn(2, 3, 6, generator=g, dtype=torch.float64)
    basis = torch.linalg.qr(torch.randn(6, 6, generator=g, dtype=torch.float64))[0].T
    basis = basis.expand(2, 6, 6)
    covariance = torch.diag(torch.linspace(1.0, 3.0, 6, dtype=torch.float64)).expand(2, 6, 6)
    assert lineage.subspace_drift(weight, weight.clone(), basis, covariance).tolist() == [0.0, 0.0]
    moved = weight.clone()
    moved[1, 0, 0] += 0.5
    drift = lineage.subspace_drift(moved, weight, basis, covariance)
    assert drift[0] == 0.0 and drift[1] > 1e-4


# --- the end of a stream: solve_stack_ ------------------------------------------------------
def _weights(stack: nn.Sequential) -> list[torch.Tensor]:
    return [m.weight.clone() for m in stack.modules() if isinstance(m, IncSFA)]


def test_solve_stack_solves_the_top_and_leaves_the_settled_fields():
    """After a pass all at once the top's features lag its statistics (its last periodic
    solve); ``solve_stack_`` gives it the features of all of them, exactly its own
    ``solve_()``, and leaves the settled fields' map, the one the top learned from."""
    import copy

    torch.manual_seed(0)
    stack = _stack()
    fields, _, top = stack
    for chunk in _images(7_900, seed=8).split(100):
        stack(chunk)
    assert fields.settled
    n, period = int(top.whitening.n_samples), top.orthonormalize_every
    assert n > 2 * period and n % period  # the top's last solve is behind its statistics
    before = _weights(stack)
    alone = copy.deepcopy(top).solve_()
    assert lineage.solve_stack_(stack) is stack
    after = _weights(stack)
    for field_before, field_after in zip(before[:-1], after[:-1], strict=True):
        assert torch.equal(field_before, field_after)  # settled: its map stays
    assert not torch.equal(before[-1], after[-1])  # the top moved to all its statistics
    torch.testing.assert_close(after[-1], alone.weight, rtol=0, atol=0)


def test_solve_stack_leaves_fields_read_while_they_learn_and_frozen_layers():
    """Fields that never settle were read while they learned: solving them would move
    the map under what the top holds, so only the top solves. A frozen (eval-mode) top,
    a CCIPCA and a CIMCA layer have nothing the helper may solve."""
    torch.manual_seed(0)
    stack = _stack(settle=False)
    fields, _, top = stack
    for chunk in _images(3_050, seed=8).split(50):
        stack(chunk)
    assert not fields.settled and int(top.whitening.n_samples) > 0
    before = _weights(stack)
    lineage.solve_stack_(stack)
    after = _weights(stack)
    assert all(torch.equal(a, b) for a, b in zip(before[:-1], after[:-1], strict=True))
    assert not torch.equal(before[-1], after[-1])
    # Frozen: a fixed map, left alone.
    top.eval()
    frozen = top.weight.clone()
    for chunk in _images(500, seed=9).split(50):
        stack[:2](chunk)  # the fields go on learning; the top is not fed
    lineage.solve_stack_(stack)
    assert torch.equal(top.weight, frozen)
    # Nothing to solve: step-by-step learners.
    pca = CCIPCA(6, 3)
    pca(_mixed_stream(500, seed=1))
    cimca = IncSFA(6, 2, whitening_dim=4, rule="cimca")
    cimca(_mixed_stream(500, seed=1))
    weights = (pca.weight.clone(), cimca.weight.clone())
    lineage.solve_stack_(nn.Sequential(pca))
    lineage.solve_stack_(cimca)
    assert torch.equal(pca.weight, weights[0]) and torch.equal(cimca.weight, weights[1])


def test_receptive_fields_solve_is_every_fields_own_solve():
    import copy

    torch.manual_seed(0)
    fields = ReceptiveFields(IncSFA, image_size=8, field_size=4, stride=4, out_features=2,
                             whitening_dim=4)  # fmt: skip
    fields(_images(1_000, seed=3))  # 1,000 samples: 40 past the last solve (every 64)
    alone = [copy.deepcopy(layer).solve_() for layer in fields.layers]
    before = [layer.weight.clone() for layer in fields.layers]
    assert fields.solve_() is fields
    for layer, own, old in zip(fields.layers, alone, before, strict=True):
        torch.testing.assert_close(layer.weight, own.weight, rtol=0, atol=0)
        assert not torch.equal(layer.weight, old)
    pcas = ReceptiveFields(CCIPCA, image_size=8, field_size=4, stride=4, n_components=2)
    with pytest.raises(TypeError, match="CCIPCA has no solve_"):
        pcas.solve_()
    cimca = ReceptiveFields(IncSFA, image_size=8, field_size=4, stride=4, out_features=2,
                            whitening_dim=4, rule="cimca")  # fmt: skip
    cimca(_images(300, seed=3))
    kept = [layer.state_dict() for layer in cimca.layers]
    with pytest.raises(ValueError, match="rule='cimca'"):
        cimca.solve_()
    for layer, state in zip(cimca.layers, kept, strict=True):
        for name, value in layer.state_dict().items():
            assert torch.equal(value, state[name]), name


def test_a_call_refused_inside_the_guard_keeps_the_fields_forgetting(monkeypatch):
    """Each field of a ReceptiveFields keeps its own forgetting: a refused call puts back
    every field's countdown (here: forgetting until it holds 600 samples), not only the
    container's lineage."""
    fields = ReceptiveFields(IncSFA, image_size=8, field_size=4, stride=4, out_features=2,
                             whitening_dim=4)  # fmt: skip
    fields(_tagged(_images(300, seed=1), 0))  # from a learning layer: forgetting
    fields(_images(100, seed=2))  # its input stopped learning: until 2 x 300 samples
    assert {layer.__dict__["_forget_until"] for layer in fields.layers} == {600}

    def refuse(*args, **kwargs):
        raise RuntimeError("refused")

    monkeypatch.setattr(fields, "_learn_independent", refuse)
    with pytest.raises(RuntimeError, match="refused"):
        fields(_tagged(_images(100, seed=3), 0))
    assert {layer.__dict__["_forget_until"] for layer in fields.layers} == {600}
    assert {layer.amnesia for layer in fields.layers} == {lineage.STACKED_AMNESIA}
