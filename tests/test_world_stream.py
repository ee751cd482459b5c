"""Training on streams of fresh homes: the stream, the env slots that use it, the presets that
choose it, and the numpy LL the HL env rolls out with."""

import numpy as np
import pytest
import torch

from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.worlds.reachability import WorldMap, sample_start_goal
from training.envs.flat import FlatEnvConfig, FlatNavVecEnv
from training.envs.hl import HLEnvConfig, HLVecEnv
from training.envs.ll import LLEnvConfig, LLVecEnv
from training.envs.perception import PewLabelPerception
from training.nets.checkpoint import trained_on
from training.nets.fast_policy import NumpyMLP
from training.nets.policy import Actor, QNet, hl_obs_scale, ll_obs_scale
from training.pew.labels import pew_labels
from training.presets import FLAT_PRESETS, HL_PRESETS, LL_PRESETS, typed_preset_help
from training.worlds.nav_worlds import NavWorld, load_nav_worlds, policy_world_seeds
from training.worlds.slots import Worlds, WorldSlots, stream_start_worlds
from training.worlds.stream import (
    STREAM_SEEDS,
    StreamConfig,
    WorldStream,
    stream_seeds,
    stream_world,
)

SPEC = DEFAULT_SPEC
INLINE = StreamConfig(episodes_per_world=2, background=False)


def test_stream_seeds_are_distinct_train_seeds_in_a_fixed_order():
    first = [s for _, s in zip(range(200), stream_seeds(3), strict=False)]
    again = [s for _, s in zip(range(200), stream_seeds(3), strict=False)]
    other = [s for _, s in zip(range(200), stream_seeds(4), strict=False)]
    assert first == again and first != other
    assert len(set(first)) == 200
    assert all(s in STREAM_SEEDS for s in first)


def test_stream_world_is_deterministic_and_within_its_ranges():
    cfg = StreamConfig()
    seeds = [s for _, s in zip(range(6), stream_seeds(0), strict=False)]
    for seed in seeds:
        world = stream_world(seed, cfg)
        assert world.to_json() == stream_world(seed, cfg).to_json()
        drawn = world.meta["stream"]
        assert cfg.area_m2[0] <= drawn["area_m2"] <= cfg.area_m2[1]
        assert cfg.rooms[0] <= drawn["rooms"] <= cfg.rooms[1]
        assert cfg.furniture_keep[0] <= drawn["furniture_keep"] <= cfg.furniture_keep[1]
        # Thinning removes pieces, never walls, and the home stays one connected free space.
        full = stream_world(seed, StreamConfig(furniture_keep=(1.0, 1.0)))
        walls = [b for b in full.boxes if b.kind == "wall"]
        assert [b for b in world.boxes if b.kind == "wall"] == walls
        kept = len(world.boxes) - len(walls)
        assert kept == round(drawn["furniture_keep"] * (len(full.boxes) - len(walls)))
        wmap = WorldMap(world, SPEC.robot.body_radius)
        pair = sample_start_goal(wmap, np.random.default_rng(0), (2.0, 10.0), n=1)[0]
        assert np.isfinite(pair.geodesic)


def test_background_stream_hands_out_the_homes_of_its_seed_order():
    with WorldStream(StreamConfig(prefetch=2), seed=5) as stream:
        got = [stream.take(block=True) for _ in range(3)]
        proc = stream._proc
    seeds = [s for _, s in zip(range(3), stream_seeds(5), strict=False)]
    expected = [stream_world(s, StreamConfig()) for s in seeds]
    assert [w.to_json() for w in got] == [w.to_json() for w in expected]
    assert proc.poll() is not None  # closed on exit: no generator left behind


def test_stream_config_refuses_bad_ranges():
    with pytest.raises(ValueError, match="area_m2"):
        StreamConfig(area_m2=(300.0, 100.0))
    with pytest.raises(ValueError, match="furniture_keep"):
        StreamConfig(furniture_keep=(0.5, 1.5))


def test_slots_move_to_fresh_homes_and_the_checkpoint_records_them():
    stream = WorldStream(INLINE, seed=1)
    worlds = stream_start_worlds(stream, 2, SPEC)
    slots = WorldSlots(worlds, 2, SPEC, stream)
    renamed = []
    slots.on_swap.append(lambda i, nav: renamed.append((i, nav.world.name)))
    start = [w.world.name for w in slots.worlds]
    for _ in range(2):  # two episodes per world: no swap yet
        assert slots.next_episode(0) == 0
    assert slots.worlds[0].world.name == start[0]
    slots.next_episode(0)  # the third episode runs in a fresh home
    assert slots.worlds[0].world.name not in start and slots.worlds[1].world.name == start[1]
    assert renamed == [(0, slots.worlds[0].world.name)]
    assert len(slots.seen) == 3 and len(slots.maps) == 2

    class Env:
        worlds_seen = slots.seen

    record = trained_on(Env(), {"trained": ["seed-1"], "selected": ["val-00"]})
    assert record == {"trained": sorted(slots.seen | {"seed-1"}), "selected": ["val-00"]}


def test_slots_in_sequence_run_every_slot_in_one_world_at_a_time():
    worlds = load_nav_worlds(policy_world_seeds(2), SPEC)
    slots = WorldSlots(worlds, 3, SPEC, sequence_episodes=4, with_maps=False)
    order = [slots.next_episode(k % 3) for k in range(10)]
    assert order == [0, 0, 0, 0, 1, 1, 1, 1, 1, 1]  # stays in the last world once done


def test_slots_refuse_a_stream_without_one_world_per_slot():
    stream = WorldStream(INLINE)
    with pytest.raises(ValueError, match="one starting world per slot"):
        WorldSlots(stream_start_worlds(stream, 1, SPEC), 2, SPEC, stream)


def test_an_env_takes_its_world_slots_whole():
    """Worlds.slots is the one object an env's worlds come from (its starting worlds, stream
    and sequence): the env runs in them, and refuses a second source beside them."""
    slots = Worlds(fixed=2, sequence_episodes=3).slots(3, SPEC)
    env = FlatNavVecEnv(FlatEnvConfig(n_envs=3, episode_time_s=0.5), SPEC, slots=slots)
    assert env.slots is slots and env.worlds is slots.worlds
    env.reset(seed=0)
    assert list(env.world_of) == [0, 0, 0]  # the sequence's first three episodes
    for _ in range(5):  # standing still: every episode runs out of time at the fifth step
        *_, info = env.step(np.zeros((3, 2)))
    assert list(info["done_idx"]) == [0, 1, 2] and list(env.world_of) == [1, 1, 1]
    with pytest.raises(ValueError, match="belong to another env"):
        LLVecEnv(LLEnvConfig(n_envs=3), SPEC, slots=slots)
    fresh = Worlds(fixed=1).slots(3, SPEC, with_maps=False)
    with pytest.raises(ValueError, match="give no worlds, stream or sequence_episodes"):
        LLVecEnv(LLEnvConfig(n_envs=3, sequence_episodes=2), SPEC, slots=fresh)
    with pytest.raises(ValueError, match="3 world slots for 2 robots"):
        LLVecEnv(LLEnvConfig(n_envs=2), SPEC, slots=fresh)
    with pytest.raises(ValueError, match="need their maps"):
        FlatNavVecEnv(FlatEnvConfig(n_envs=3), SPEC, slots=fresh)
    assert LLVecEnv(LLEnvConfig(n_envs=3), SPEC, slots=fresh).slots is fresh


def _ll_actor() -> Actor:
    torch.manual_seed(0)
    return Actor(ll_obs_scale(SPEC), hidden=64)


def test_streamed_hl_env_runs_and_the_oracle_follows_the_new_homes():
    stream = WorldStream(StreamConfig(episodes_per_world=1, background=False), seed=2)
    worlds = stream_start_worlds(stream, 2, SPEC)
    oracle = PewLabelPerception(worlds, SPEC)
    env = HLVecEnv(HLEnvConfig(n_envs=2), NumpyMLP(_ll_actor()), oracle, SPEC, 0, worlds, stream)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(40):
        obs, *_ = env.step(rng.integers(0, env.n_actions, 2))
        if len(env.worlds_seen) > 3:
            break
    assert len(env.worlds_seen) > 2, "no slot moved to a fresh home"
    # The oracle labels what the slot's current home holds, not the home it started in.
    for k in range(2):
        nav = env.worlds[env.world_of[k]]
        want = pew_labels(env.poses[k : k + 1], nav.backend.cast, nav.is_blocked, SPEC)
        n = SPEC.lidar.policy_beams + 2
        assert np.allclose(obs[k, n:], want.reshape(-1), atol=1e-6)
    env.close()


def test_streamed_ll_env_moves_on_per_subgoal_episode():
    stream = WorldStream(StreamConfig(episodes_per_world=3, background=False), seed=3)
    env = LLVecEnv(LLEnvConfig(n_envs=2), SPEC, 0, stream_start_worlds(stream, 2, SPEC), stream)
    env.reset(seed=0)
    for _ in range(300):
        env.step(np.ones((2, 2)))  # straight ahead: collisions end episodes quickly
    assert len(env.worlds_seen) > 2
    env.close()


def test_numpy_mlp_matches_torch():
    x = np.random.default_rng(0).uniform(-1, 4, (16, SPEC.ll_obs_dim)).astype(np.float32)
    actor = _ll_actor()
    with torch.no_grad():
        want = actor(torch.from_numpy(x)).numpy()
    assert np.allclose(NumpyMLP(actor)(x), want, atol=1e-5)
    q = QNet(hl_obs_scale(SPEC, 0), 23, (32, 16))
    xq = x[:, : SPEC.lidar.policy_beams + 2]
    with torch.no_grad():
        want_q = q(torch.from_numpy(xq)).numpy()
    assert np.allclose(NumpyMLP(q)(xq), want_q, atol=1e-5)
    with pytest.raises(TypeError, match="cannot run"):
        NumpyMLP(torch.nn.Sequential(torch.nn.Linear(3, 3), torch.nn.Dropout()))


def test_presets_paper_is_the_papers_algorithm_and_help_lists_every_preset():
    assert FLAT_PRESETS["paper"].ddpg.policy_delay == 1
    assert not FLAT_PRESETS["paper"].ddpg.twin_critics
    assert LL_PRESETS["paper"].ddpg.policy_delay == 1
    assert LL_PRESETS["paper"].ddpg.target_noise == 0.0
    assert HL_PRESETS["paper"].worlds.sequence_episodes > 0
    assert HL_PRESETS["long"].dqn.total_steps == 10 * HL_PRESETS["fixed10"].dqn.total_steps
    for presets in (HL_PRESETS, FLAT_PRESETS, LL_PRESETS):
        assert presets["default"].worlds.stream is not None
        assert presets["fixed10"].worlds.stream is None
        text = typed_preset_help(presets)
        for name in presets:
            assert f"{name}: " in text
    assert "total_steps=400000" in typed_preset_help(HL_PRESETS)


def test_nav_world_from_a_streamed_home_has_free_space():
    world = stream_world(next(stream_seeds(9)), StreamConfig())
    nav = NavWorld(world, SPEC)
    poses = nav.sample_free_poses(np.random.default_rng(0), 8, 0.05)
    assert not nav.backend.collides(poses[:, :2]).any()


def test_a_scan_share_turns_that_share_of_homes_into_slam_maps_and_zero_changes_nothing():
    seeds = [s for _, s in zip(range(16), stream_seeds(2), strict=False)]
    half = StreamConfig(scan_share=0.5)
    scanned = []
    for seed in seeds:
        plain = stream_world(seed, StreamConfig())
        home = stream_world(seed, half)
        assert stream_world(seed, StreamConfig(scan_share=0.0)).to_json() == plain.to_json()
        if home.meta.get("source") == "scanned":
            scanned.append(seed)
            assert home.meta["plan"] == plain.name and home.meta["stream"] == plain.meta["stream"]
            wmap = WorldMap(home, SPEC.robot.body_radius)
            pair = sample_start_goal(wmap, np.random.default_rng(0), (2.0, 10.0), n=1)[0]
            assert np.isfinite(pair.geodesic)
        else:
            assert home.to_json() == plain.to_json()
    assert 3 <= len(scanned) <= 13  # binomial(16, 0.5): outside this with p < 0.005
    assert stream_world(seeds[0], StreamConfig(scan_share=1.0)).meta["source"] == "scanned"
    with pytest.raises(ValueError, match="scan_share"):
        StreamConfig(scan_share=1.5)
