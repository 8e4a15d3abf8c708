"""The training records of an egocentric online stack (experiments.egocentric.layer_curves,
layer_log, figures): what a record holds against independent computations, that
recording changes nothing, that a seed makes the pass reproducible, and the files and
TensorBoard tags a recorded run writes."""

from __future__ import annotations

import json

import pytest
import torch

from experiments.egocentric.figures import centre_field, onto, state_map_image
from experiments.egocentric.hierarchy import main
from experiments.egocentric.layer_curves import layer_record, stage_names, stage_outputs
from experiments.egocentric.layer_log import LayerLog
from experiments.egocentric.measures import position_pvfs
from experiments.egocentric.stacks import Architecture, online_features
from experiments.envs.egocentric import EgoWorld, ego_random_walk
from experiments.room.tensorboard_log import WALL_RGB, feature_map_image
from torch_incsfa import IncSFA, ReceptiveFields
from torch_incsfa.reference import subspace_similarity

ARCH = Architecture("test", field_px=4, stride=2, field_features=2, stages=((6, None), (3, 20)))


@pytest.fixture(autouse=True)
def _settle_early(monkeypatch):
    """The test world's small stack settles within a few thousand samples: no minimum
    (the default, lineage.SETTLE_AFTER, is tested in tests/test_lineage.py)."""
    for layer in (IncSFA, ReceptiveFields):
        monkeypatch.setattr(layer, "settle_after", 0)


@pytest.fixture(scope="module")
def walk():
    world = EgoWorld("GridMaze-7", k=5, tile_px=2, texture_seed=3)
    states, is_init = ego_random_walk(world, 12_000, generator=torch.Generator().manual_seed(1))
    return world, states, is_init


def _recorded(world, states, is_init, every=1_000, **kwargs):
    pvfs = position_pvfs(world, 4)[:, 1:]
    rows, kept = [], {}

    def on_record(stack, step):
        kept["stack"] = stack
        outputs = stage_outputs(stack, world.views.reshape(world.n_states, -1))
        row, kept["maps"] = layer_record(stack, outputs, pvfs, step, kept.get("maps"))
        rows.append(row)

    online, _ = online_features(world, states, is_init, ARCH, on_record=on_record,
                                record_every=every, **kwargs)  # fmt: skip
    return online, rows, kept["stack"], pvfs


def test_records_hold_each_stage_and_change_nothing(walk):
    world, states, is_init = walk
    online, rows, stack, pvfs = _recorded(world, states, is_init, seed=4)
    plain, _ = online_features(world, states, is_init, ARCH, seed=4)
    assert torch.equal(online, plain)  # recording leaves the pass as it was
    assert [r["step"] for r in rows] == list(range(1_000, 12_001, 1_000))
    assert stage_names(stack) == ["fields", "stage 2", "top"]
    samples = torch.tensor([[s["samples"] for s in r["stages"]] for r in rows])  # (records, 3)
    # All at once, the stages settle bottom up (torch_incsfa.lineage): a stage learns
    # until it settles and then for good not, and the one above learns only from then on,
    # so every sample of the walk goes to exactly one stage, in order, none restarts.
    for below in range(2):
        final = samples[-1, below]
        assert (samples[-4:, below] == final).all()  # settled for good
        reached = int(torch.nonzero(samples[:, below] == final)[0])
        assert (samples[:reached, below + 1] == 0).all()  # the one above waited
    assert int(samples[-1].sum()) == 12_000
    assert int(samples[-1, 2]) > 0 and not stack[-1].settled  # nothing reads the top
    last = rows[-1]["stages"]
    assert rows[0]["stages"][0]["drift"] is None and last[0]["drift"] == 0.0  # settled
    # The top's read-out is its own first 3 features against the PVFs, as measured at the end.
    top = subspace_similarity(online[:, :3], pvfs)
    assert last[-1]["pvf_readout"] == pytest.approx(top.tolist(), abs=1e-4)
    assert min(top.tolist()) > 0.95
    # A stage's read-out: the PVFs against all of its outputs.
    fields = stage_outputs(stack, world.views.reshape(world.n_states, -1))[0][0]
    assert fields.shape == (world.n_states, stack[0].out_features)
    assert last[0]["pvf_readout"] == pytest.approx(
        subspace_similarity(pvfs, fields).tolist(), abs=1e-4
    )


def test_a_seed_makes_the_pass_reproducible_and_leaves_the_global_rng(walk):
    world, states, is_init = walk
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    a, _ = online_features(world, states, is_init, ARCH, seed=7)
    assert torch.equal(torch.random.get_rng_state(), before)
    b, _ = online_features(world, states, is_init, ARCH, seed=7)
    c, _ = online_features(world, states, is_init, ARCH, seed=8)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)  # the random starts feed the stages above
    with pytest.raises(ValueError, match="record_every"):
        online_features(world, states, is_init, ARCH, on_record=lambda *_: None)


def test_state_map_image_puts_each_heading_in_its_own_copy_of_the_layout():
    world = EgoWorld("GridMaze-7", k=5, tile_px=2)
    height, width = world.layout.free.shape
    values = torch.zeros(world.n_states, 1)
    values[world.state_heading == 2] = 1.0  # facing down: the third copy, the rest white
    image = state_map_image(values, world, cell_px=1)
    assert tuple(image.shape) == (height, 4 * width + 3, 3)
    red = feature_map_image(torch.ones(2, 1), [(0, 0), (0, 1)], cell_px=1)[0, 0]
    r, c = world.layout.cells[0]
    for heading in range(4):
        pixel = image[r, c + heading * (width + 1)]
        assert torch.equal(pixel, red) == (heading == 2)
    assert image[0, width].tolist() == list(WALL_RGB)  # the wall column between two copies
    with pytest.raises(ValueError, match="outside the 2 x 2 grid"):
        feature_map_image(torch.ones(1, 1), [(2, 0)], grid=(2, 2))


def test_centre_field_takes_the_middle_fields_features():
    fields = torch.arange(5 * 6, dtype=torch.float64).reshape(1, 30).repeat(2, 1)  # F 5, J_f 6
    assert centre_field(fields, 6, 3)[0].tolist() == [12.0, 13.0, 14.0]
    assert centre_field(fields, 6, 9).shape == (2, 6)


def test_a_recorded_run_writes_its_curves_figures_and_tensorboard(walk, tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    world, states, is_init = walk
    log = LayerLog(world, position_pvfs(world, 4)[:, 1:], tmp_path / "run", "test", 2)
    online_features(world, states, is_init, ARCH, on_record=log, record_every=4_000)
    paths = log.finish()
    assert [p.name for p in paths] == ["layer_curves.json", "layers.png", "layer_curves.png"]
    records = json.loads(paths[0].read_text())
    assert [r["step"] for r in records] == [4_000, 8_000, 12_000]
    events = EventAccumulator(str(tmp_path / "run" / "tensorboard")).Reload()
    scalars = set(events.Tags()["scalars"])
    for stage in ("fields", "stage_2", "top"):
        assert {f"layers/{stage}/samples", f"layers/{stage}/version"} <= scalars
        assert f"layers/{stage}/maps" in events.Tags()["images"]
    assert "layers/top/pvf_readout_cc3" in scalars
    steps = [e.step for e in events.Scalars("layers/top/pvf_readout_cc1")]
    assert steps == [r["step"] for r in records if r["stages"][-1]["pvf_readout"]]
    assert events.Scalars("layers/top/pvf_readout_cc1")[-1].value == pytest.approx(
        records[-1]["stages"][-1]["pvf_readout"][0], abs=1e-6
    )


def test_the_command_refuses_figures_without_online(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--layouts", "GridMaze-7", "--figures", str(tmp_path)])
    assert "--figures records the online stacks" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--layouts", "GridMaze-7", "--online", "--records", "0"])
    assert not any(tmp_path.iterdir())


def test_onto_recovers_targets_inside_the_span_and_nothing_outside():
    g = torch.Generator().manual_seed(0)
    targets = torch.randn(50, 2, generator=g, dtype=torch.float64)
    mixed = targets @ torch.randn(2, 3, generator=g, dtype=torch.float64) + 5.0
    assert torch.allclose(onto(mixed, targets), targets - targets.mean(0), atol=1e-10)
    centred = targets - targets.mean(0)
    other = torch.randn(50, 1, generator=g, dtype=torch.float64)
    other = other - other.mean(0)
    orthogonal = other - centred @ torch.linalg.lstsq(centred, other).solution
    assert float(onto(orthogonal, targets).abs().max()) < 1e-10  # none of the targets in it


def test_layer_by_layer_records_a_stage_waiting_then_learning_then_frozen(walk):
    """Thirds of 4,000 steps: the top has learned nothing at 1,000 (no read-out, no
    drift), the fields are frozen from 4,000 on (samples fixed, then drift 0)."""
    world, states, is_init = walk
    _, rows, _, _ = _recorded(world, states, is_init, training="layer-by-layer", seed=0)
    by_step = {r["step"]: {s["stage"]: s for s in r["stages"]} for r in rows}
    assert by_step[1_000]["top"]["samples"] == 0
    assert by_step[1_000]["top"]["pvf_readout"] is None and by_step[1_000]["top"]["drift"] is None
    assert by_step[5_000]["fields"]["samples"] == by_step[12_000]["fields"]["samples"] == 4_000
    assert by_step[6_000]["fields"]["drift"] == 0.0  # (at 5,000: the solve at 4,000)
    assert by_step[12_000]["top"]["samples"] == 4_000
