"""IncSFATransform / CCIPCATransform in real torchrl pipelines: a TransformedEnv of the
visual room, a Collector with a random policy, SerialEnv workers, a replay buffer.

The reference is always a separate layer fed by hand: the collected frames, one step at
a time, with episode starts derived from ``done`` (not from ``is_init``)."""

from __future__ import annotations

import io

import pytest
import torch
from torch import Tensor

pytest.importorskip("torchrl")

from tensordict import TensorDict
from torchrl.collectors import Collector, RandomPolicy
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, FlattenObservation, InitTracker, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl_batches import collect, starts_from_done

from experiments.envs import VisualRoom
from torch_incsfa import CCIPCA, CIMCA, IncSFA
from torch_incsfa.contrib.torchrl import CCIPCATransform, IncSFATransform, update_features

# Each rule learns through its own code (native loops of one and of B streams).
RULES = {"eigen": {}, "cimca": {"rule": CIMCA(lr=0.01)}}


def _sfa(rule: str = "eigen", seed: int = 0) -> IncSFA:
    torch.manual_seed(seed)  # the slow features start from torch.randn
    return IncSFA(900, 3, whitening_dim=6, **RULES[rule])


def _room(seed: int) -> VisualRoom:
    # The goal one step from the start: episodes end at different times (terminated),
    # besides the collector's truncation after 13 frames.
    return VisualRoom("inner-room", seed=seed, start=(1, 4))


def _eval(layer: IncSFA | CCIPCA, x: Tensor) -> Tensor:
    was = layer.training
    layer.eval()
    y = layer(x)
    layer.train(was)
    return y


def _eval_rows(layer: IncSFA, x: Tensor) -> Tensor:
    """The eval map one observation at a time, as an unbatched env computes it (a
    matrix product of a whole batch may round differently)."""
    return torch.stack([_eval(layer, row) for row in x.reshape(-1, x.shape[-1])]).reshape(
        *x.shape[:-1], -1
    )


def _replay_by_hand(layer, batches, starts, key="slow_features") -> None:
    """Feed ``layer`` the batches' root observations one step at a time, asserting before
    each step that the transform's features are the layer's eval map of the root (before
    learning it) and, after it, of the next observation: bit-identical."""
    for batch, start in zip(batches, starts, strict=True):
        batched = batch.batch_dims == 2
        steps = batch.shape[-1]
        for t in range(steps):
            step = batch[:, t] if batched else batch[t]
            x = step["observation"].reshape(*step.batch_size, -1)  # (B, I) or (I,)
            assert torch.equal(step[key], _eval(layer, x)), t
            if isinstance(layer, CCIPCA):
                layer.update(x.reshape(-1, 900))  # (B, I): the B samples in worker order
            elif batched:
                layer.update(x[:, None], is_init=start[:, t : t + 1])  # (B, 1, I), (B, 1)
            else:
                layer.update(x, is_init=start[t : t + 1])  # (I,), (1,)
            following = step["next", "observation"].reshape(*step.batch_size, -1)
            assert torch.equal(step["next", key], _eval(layer, following)), t


def _assert_same_buffers(a, b) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key


def _env(transform, seed: int = 0, *, init_tracker: bool = True) -> TransformedEnv:
    parts = [InitTracker(), transform] if init_tracker else [transform]
    return TransformedEnv(_room(seed), Compose(*parts))


@pytest.mark.parametrize("rule", RULES)
def test_transform_learns_each_acted_on_frame_once_and_maps_before_learning(rule: str) -> None:
    transform = IncSFATransform(_sfa(rule))
    batches = collect(_env(transform), 3, 40)
    starts = starts_from_done(batches)
    # Resets inside the batches, both kinds: terminated (the goal) and truncated (13 frames).
    assert int(sum(s[1:].sum() for s in starts)) >= 6
    terminated = sum(int(b["next", "terminated"].sum()) for b in batches)
    truncated = sum(int(b["next", "truncated"].sum()) for b in batches)
    assert terminated >= 3 and truncated >= 1
    for batch, start in zip(batches, starts, strict=True):
        assert torch.equal(batch["is_init"].squeeze(-1), start)  # InitTracker agrees
    reference = _sfa(rule)
    _replay_by_hand(reference, batches, starts)
    _assert_same_buffers(transform.layer, reference)
    # Each root observation once: 120 samples, a derivative for every non-start.
    assert int(transform.layer.whitening.n_samples) == 120
    assert int(transform.layer.n_derivatives) == 120 - int(sum(s.sum() for s in starts))
    # ... the same frames, order and starts as update_features on the batches.
    helper = _sfa(rule)
    for batch in batches:
        update_features(helper, batch)
    _assert_same_buffers(transform.layer, helper)


def test_without_init_tracker_the_reset_observations_start_episodes() -> None:
    transform = IncSFATransform(_sfa())
    env = _env(transform, init_tracker=False)
    # Two collectors one after the other: the second one's reset (no "_reset" mask)
    # starts an episode of a layer that has learned already.
    batches = collect(env, 1, 40) + collect(env, 1, 40)
    assert "is_init" not in batches[0].keys()
    starts = starts_from_done(batches[:1]) + starts_from_done(batches[1:])
    assert bool(starts[1][0]) and int(sum(s[1:].sum() for s in starts)) >= 4
    reference = _sfa()
    _replay_by_hand(reference, batches, starts)
    _assert_same_buffers(transform.layer, reference)


@pytest.mark.parametrize("rule", RULES)
def test_batched_env_of_two_workers_is_two_parallel_streams(rule: str) -> None:
    transform = IncSFATransform(_sfa(rule))
    env = TransformedEnv(SerialEnv(2, lambda: _room(1)), Compose(InitTracker(), transform))
    env.set_seed(1)
    batches = collect(env, 2, 60)
    assert batches[0].batch_size == (2, 30)  # [B, T]
    starts = starts_from_done(batches)
    # Partial resets: at some steps one worker starts an episode and the other does not.
    assert any(bool((s[0] != s[1]).any()) for s in starts)
    reference = _sfa(rule)
    _replay_by_hand(reference, batches, starts)
    assert transform.layer.n_streams == 2
    _assert_same_buffers(transform.layer, reference)
    # One (2, T, I) call per batch leaves the same buffers.
    direct = _sfa(rule)
    for batch, start in zip(batches, starts, strict=True):
        direct.update(batch["observation"].reshape(2, 30, -1), is_init=start)
    _assert_same_buffers(transform.layer, direct)


def _steps(env, root: TensorDict, n: int) -> tuple[TensorDict, TensorDict]:
    """``n`` random steps from ``root`` (the collectors' step_and_maybe_reset loop):
    the stacked steps and the root to continue from."""
    policy, steps = RandomPolicy(env.action_spec), []
    for _ in range(n):
        step, root = env.step_and_maybe_reset(policy(root))
        steps.append(step.clone())
    return torch.stack(steps), root


def test_the_root_init_key_entry_decides_the_episode_starts() -> None:
    transform = IncSFATransform(_sfa(), init_key="cut")
    env = TransformedEnv(VisualRoom(seed=1), Compose(InitTracker("cut"), transform))
    torch.manual_seed(0)
    first, root = _steps(env, env.reset(), 5)
    root["cut"] = torch.ones(1, dtype=torch.bool)  # the user cuts the stream here
    second, _ = _steps(env, root, 5)
    steps = torch.cat([first, second])
    starts = torch.zeros(10, dtype=torch.bool)
    starts[[0, 5]] = True
    assert torch.equal(steps["cut"].squeeze(-1), starts)
    reference = _sfa()
    reference.update(steps["observation"].reshape(10, -1), is_init=starts)
    _assert_same_buffers(transform.layer, reference)
    assert int(transform.layer.n_derivatives) == 8


def test_frozen_maps_only_unfreeze_restarts_the_streams_and_frozen_copy_is_independent(
    snapshot, unchanged
) -> None:
    transform = IncSFATransform(_sfa())
    env = TransformedEnv(VisualRoom(seed=0), Compose(InitTracker(), transform))  # no goal
    torch.manual_seed(0)
    _, root = _steps(env, env.reset(), 30)
    learned = snapshot(transform.layer)
    copy = transform.frozen_copy()
    assert copy.frozen and not transform.frozen and copy.parent is None
    for name, buffer in copy.layer.state_dict().items():
        assert buffer.data_ptr() != transform.layer.state_dict()[name].data_ptr(), name
    # Frozen: the features of the fixed layer, no buffer changes.
    transform.freeze()
    with unchanged(transform.layer):
        frozen, root = _steps(env, root, 20)
    flat = frozen["next", "observation"].reshape(20, -1)
    assert torch.equal(frozen["next", "slow_features"], _eval_rows(transform.layer, flat))
    # Unfrozen, it learns again, the same episode going on; the first frame learned
    # starts a new one for the layer (no temporal difference spans the 20 frames it did
    # not learn), as for a reference layer fed those frames.
    transform.unfreeze()
    more, _ = _steps(env, root, 15)
    assert not bool(more["is_init"].any())  # mid-episode
    reference = _sfa()
    reference.load_state_dict(learned)
    starts = torch.zeros(15, dtype=torch.bool)
    starts[0] = True
    reference.update(more["observation"].reshape(15, -1), is_init=starts)
    _assert_same_buffers(transform.layer, reference)
    # torchrl clones the transforms of an env it rebuilds (a collector appending a
    # StepCounter): the clone learns the same layer and follows freeze() of the original.
    collector = Collector(
        env, RandomPolicy(env.action_spec), frames_per_batch=10, total_frames=20,
        max_frames_per_traj=7,
    )  # fmt: skip
    clone = collector.env.transform[1]
    assert isinstance(clone, IncSFATransform) and clone is not transform
    assert clone.layer is transform.layer
    transform.freeze()
    with unchanged(transform.layer):
        assert sum(batch.numel() for batch in collector) == 20
    collector.shutdown()
    # The copy kept the state of the moment it was made, and never learns.
    before = snapshot(copy.layer)
    assert all(torch.equal(before[k], v) for k, v in learned.items())
    other = TransformedEnv(_room(5), Compose(InitTracker(), copy))
    with unchanged(copy.layer):
        mapped = other.rollout(10, RandomPolicy(other.action_spec), break_when_any_done=False)
    flat = mapped["next", "observation"].reshape(10, -1)
    assert torch.equal(mapped["next", "slow_features"], _eval_rows(copy.layer, flat))


def test_state_dict_round_trip_gives_identical_outputs_and_learning() -> None:
    transform = IncSFATransform(_sfa())
    env = _env(transform)
    torch.manual_seed(0)
    env.rollout(40, RandomPolicy(env.action_spec), break_when_any_done=False)
    buffer = io.BytesIO()
    torch.save(env.state_dict(), buffer)  # the TransformedEnv's state is its transforms'
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    assert any(key.endswith("layer.mca_weights") for key in state)
    fresh = IncSFATransform(_sfa(seed=7))  # other random slow features to start from
    fresh_env = _env(fresh)
    fresh_env.load_state_dict(state)
    _assert_same_buffers(fresh.layer, transform.layer)
    data = TensorDict({"observation": torch.randn(5, 30, 30)}, [5])
    assert torch.equal(fresh(data.clone())["slow_features"], transform(data)["slow_features"])
    # Both continue the same stream identically (previous_input is part of the state).
    follow = torch.randn(20, 900)
    transform.layer.update(follow)
    fresh.layer.update(follow)
    _assert_same_buffers(fresh.layer, transform.layer)


def test_outside_an_env_and_in_a_replay_buffer_it_is_a_pure_map(snapshot, unchanged) -> None:
    transform = IncSFATransform(_sfa())
    batch = collect(_env(transform), 1, 40)[0]
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100), batch_size=16, transform=transform
    )
    with unchanged(transform.layer):  # unfrozen, yet it never learns out of order
        buffer.extend(batch.exclude("slow_features", ("next", "slow_features")))
        sample = buffer.sample()
        direct = transform(batch.exclude("slow_features", ("next", "slow_features")))
    for data in (sample, direct):
        for key in (("observation",), ("next", "observation")):
            flat = data[key].reshape(len(data), -1)
            features = data[(*key[:-1], "slow_features")]
            assert torch.equal(features, _eval(transform.layer, flat))
    with pytest.raises(KeyError, match="'observation'"):
        transform(TensorDict({"pixels": torch.zeros(2, 900)}, [2]))


def test_bad_observations_raise_naming_the_shape_and_leave_the_layer_unchanged(unchanged):
    with pytest.raises(ValueError, match=r"shape \(60, 60\).*3600.*in_features=900"):
        big = TransformedEnv(VisualRoom(scale=2, seed=0), IncSFATransform(_sfa()))
        big.observation_spec  # noqa: B018  (the spec may be built lazily)
    transform = IncSFATransform(_sfa())
    env = _env(transform)
    torch.manual_seed(0)
    env.rollout(10, RandomPolicy(env.action_spec), break_when_any_done=False)
    td = env.reset()
    td["observation"] = torch.zeros(29, 30)
    td["action"] = env.action_spec.rand()
    with unchanged(transform.layer), pytest.raises(ValueError, match=r"shape \(29, 30\)"):
        env.step(td)
    nan = env.reset()
    nan["observation"] = torch.full((30, 30), float("nan"))
    nan["action"] = env.action_spec.rand()
    with unchanged(transform.layer), pytest.raises(ValueError, match="IncSFA"):
        env.step(nan)
    good = env.reset().set("action", env.action_spec.rand())
    bad_next = TensorDict({"observation": torch.zeros(30, 31)}, [])
    with unchanged(transform.layer), pytest.raises(ValueError, match=r"shape \(30, 31\)"):
        transform._step(good, bad_next)  # a bad next observation: refused before learning
    with unchanged(transform.layer), pytest.raises(KeyError, match="has no 'observation'"):
        env.rand_step()  # an action without the observation it was taken from
    with pytest.raises(TypeError, match="not both"):
        IncSFATransform(_sfa(), whitening_dim=4)
    with pytest.raises(TypeError, match="expected an instance of IncSFA, got CCIPCA"):
        IncSFATransform(CCIPCA(900, 3))
    with pytest.raises(ValueError, match="one in_key"):
        IncSFATransform(_sfa(), in_keys=["observation", "pixels"])


def test_inside_batched_env_workers_it_must_be_frozen(unchanged) -> None:
    layer = _sfa()
    layer.update(VisualRoom(seed=3).render_index(torch.arange(32).repeat(4)).reshape(-1, 900))

    def worker(transform) -> TransformedEnv:
        return TransformedEnv(_room(2), Compose(InitTracker(), transform))

    with pytest.raises(RuntimeError, match="learn separately per worker"):
        SerialEnv(2, lambda: worker(IncSFATransform(layer)))
    env = SerialEnv(2, lambda: worker(IncSFATransform(layer).freeze()))
    env.set_seed(2)
    with unchanged(layer):
        td = env.rollout(8, RandomPolicy(env.action_spec), break_when_any_done=False)
    flat = td["next", "observation"].reshape(2, 8, -1)
    assert torch.equal(td["next", "slow_features"], _eval_rows(layer, flat))


def test_partial_steps_of_a_batched_env_are_refused(unchanged) -> None:
    transform = IncSFATransform(_sfa())
    env = TransformedEnv(SerialEnv(2, lambda: _room(1)), Compose(InitTracker(), transform))
    td = env.reset().set("action", env.action_spec.rand())
    td["_step"] = torch.tensor([True, False])
    with unchanged(transform.layer), pytest.raises(RuntimeError, match="partial steps"):
        env.step(td)


def test_specs_and_dtype_move() -> None:
    transform = IncSFATransform(in_features=900, out_features=3, whitening_dim=6)
    flat = TransformedEnv(
        _room(4),
        Compose(FlattenObservation(-2, -1, in_keys=["observation"]), InitTracker(), transform),
    )
    spec = flat.observation_spec["slow_features"]
    assert spec.shape == (3,) and spec.dtype == torch.float32
    check_env_specs(flat)  # reset / step outputs match the declared specs
    batched = TransformedEnv(SerialEnv(2, lambda: _room(4)), IncSFATransform(_sfa()))
    assert batched.observation_spec["slow_features"].shape == (2, 3)
    # .to(float64) moves the statistics; features keep the observation's dtype.
    double = transform.frozen_copy().to(torch.float64)
    assert double.layer.whitening.running_mean.dtype == torch.float64
    data = TensorDict({"observation": torch.randn(4, 900)}, [4])
    out = double(data)["slow_features"]
    expected = _eval(double.layer, data["observation"])
    assert out.dtype == torch.float32 and torch.equal(out, expected)


def test_ccipca_transform_learns_the_steps_in_time_order() -> None:
    def pca() -> CCIPCA:
        return CCIPCA(900, 3)

    transform = CCIPCATransform(pca())
    env = TransformedEnv(SerialEnv(2, lambda: _room(6)), transform)
    env.set_seed(6)
    batches = collect(env, 2, 40)
    reference = pca()
    _replay_by_hand(reference, batches, [None, None], key="principal_components")
    _assert_same_buffers(transform.layer, reference)
    assert int(transform.layer.n_samples) == 80
    helper = pca()  # update_features hands CCIPCA the same time-major order
    for batch in batches:
        update_features(helper, batch)
    _assert_same_buffers(transform.layer, helper)
