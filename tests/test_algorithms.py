"""The algorithms learn: tiny-budget runs on toy tasks (fast) and the standard Gymnasium tasks
within stated budgets (slow)."""

import numpy as np
import pytest
import torch
from toy_tasks import Chain, ReachTarget

from pew_runtime.contract.spec import DEFAULT_SPEC
from training.nets.checkpoint import load_checkpoint
from training.rl.ddpg import DDPGConfig
from training.rl.ddpg import train as train_ddpg
from training.rl.dqn import DQNConfig
from training.rl.dqn import train as train_dqn


@pytest.mark.parametrize("td3", [False, True], ids=["ddpg", "td3-stabilised"])
def test_ddpg_learns_reach_target(tmp_path, td3):
    cfg = DDPGConfig(
        twin_critics=td3,
        target_noise=0.2 if td3 else 0.0,
        out=str(tmp_path),
        total_steps=4000,
        hidden=64,
        learning_starts=400,
        batch_size=64,
        buffer_size=5000,
        updates_per_env_step=0.5,
        exploration_noise=0.3,
        actor_lr=1e-3,
        critic_lr=1e-3,
        save_every=10**9,
        bf16=False,
    )
    ckpt = train_ddpg(cfg, ReachTarget(), DEFAULT_SPEC, torch.ones(2), progress=False)
    actor, _, state = load_checkpoint(ckpt)
    x = torch.rand(500, 2) * 1.6 - 0.8
    with torch.no_grad():
        err = (actor(x) - x).abs().mean().item()
    # An untrained actor is off by ~0.4 on average; the optimum is 0.
    assert err < 0.12, f"actor error {err:.3f} after {state['step']} steps"


def _chain_cfg(out, **kw) -> DQNConfig:
    base = dict(
        out=str(out),
        role="ddqn-discrete",
        total_steps=6000,
        hidden=(64, 32),
        learning_starts=500,
        buffer_size=6000,
        batch_size=64,
        lr=1e-3,
        eps_decay_fraction=0.5,
        save_every=10**9,
        double=True,
    )
    return DQNConfig(**(base | kw))


def _greedy(ckpt) -> list[int]:
    q, _, _ = load_checkpoint(ckpt)
    with torch.no_grad():
        return q(torch.eye(8)[:7]).argmax(1).tolist()


def test_dqn_learns_chain(tmp_path):
    ckpt = train_dqn(_chain_cfg(tmp_path), Chain(), DEFAULT_SPEC, torch.ones(8), 3, False)
    assert _greedy(ckpt) == [2] * 7, f"greedy actions {_greedy(ckpt)} (2 = right)"


@pytest.mark.slow
def test_ddpg_solves_pendulum(tmp_path):
    """Budget: 30k env steps, 128-unit nets; solved = mean return > -300 over 20 test episodes."""
    from training.envs.gym_adapter import GymVecAdapter

    cfg = DDPGConfig(
        out=str(tmp_path),
        total_steps=30000,
        hidden=128,
        learning_starts=2000,
        batch_size=128,
        buffer_size=50000,
        updates_per_env_step=1.0,
        exploration_noise=0.1,
        actor_lr=1e-3,
        critic_lr=1e-3,
        bf16=False,
        save_every=10**9,
    )
    ckpt = train_ddpg(
        cfg, GymVecAdapter("Pendulum-v1", n=4), DEFAULT_SPEC, torch.ones(3), progress=False
    )
    assert evaluate_gym(ckpt, "Pendulum-v1", 20) > -300


@pytest.mark.slow
def test_dqn_solves_cartpole(tmp_path):
    """Budget: 80k env steps, seed 0; solved = mean return >= 195 over 20 test episodes.

    DQN on CartPole is seed-sensitive at this budget (measured with this config: seeds 0 and 2
    reach 477 and 500, seed 1 stays near 51), so the test pins its seed.
    """
    from training.envs.gym_adapter import GymVecAdapter

    cfg = DQNConfig(
        out=str(tmp_path),
        role="ddqn-discrete",
        total_steps=80000,
        hidden=(128, 64),
        learning_starts=1000,
        buffer_size=80000,
        batch_size=64,
        lr=5e-4,
        eps_decay_fraction=0.2,
        updates_per_env_step=0.5,
        save_every=10**9,
        double=True,
        gamma=0.99,
        seed=0,
    )
    ckpt = train_dqn(
        cfg,
        GymVecAdapter("CartPole-v1", n=4),
        DEFAULT_SPEC,
        torch.ones(4),
        n_actions=2,
        progress=False,
    )
    assert evaluate_gym(ckpt, "CartPole-v1", 20) >= 195


def evaluate_gym(ckpt, env_id: str, episodes: int) -> float:
    import gymnasium as gym

    net, _, state = load_checkpoint(ckpt)
    env = gym.make(env_id)
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=10_000 + ep)
        total, done = 0.0, False
        while not done:
            with torch.no_grad():
                out = net(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
            if state["role"] == "ddqn-discrete":
                action = int(out.argmax())
            else:
                low, high = env.action_space.low, env.action_space.high
                action = low + (out + 1) * 0.5 * (high - low)
            obs, r, term, trunc, _ = env.step(action)
            total += r
            done = term or trunc
        returns.append(total)
    return float(np.mean(returns))


def test_dqn_fine_tuning_starts_from_the_given_weights_and_keeps_the_policy(tmp_path):
    trained = train_dqn(_chain_cfg(tmp_path / "a"), Chain(), DEFAULT_SPEC, torch.ones(8), 3, False)
    assert _greedy(trained) == [2] * 7
    # No update yet (learning_starts above the budget): the weights are exactly the init's.
    frozen = _chain_cfg(
        tmp_path / "b", total_steps=200, learning_starts=10**6, init_from=str(trained)
    )
    same = train_dqn(frozen, Chain(), DEFAULT_SPEC, torch.ones(8), 3, False)
    for a, b in zip(
        load_checkpoint(trained)[0].state_dict().values(),
        load_checkpoint(same)[0].state_dict().values(),
        strict=True,
    ):
        assert torch.equal(a, b)
    # Fine-tuning at epsilon 0.05 (no ramp) keeps what was learned.
    tuned_cfg = _chain_cfg(
        tmp_path / "c",
        total_steps=1500,
        learning_starts=300,
        eps_start=0.05,
        eps_end=0.05,
        lr=1e-4,
        init_from=str(trained),
    )
    tuned = train_dqn(tuned_cfg, Chain(), DEFAULT_SPEC, torch.ones(8), 3, False)
    assert _greedy(tuned) == [2] * 7
    assert load_checkpoint(tuned)[2]["config"]["init_from"] == str(trained)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"hidden": (32, 16)}, "holds a Q-network of"),
        ({"role": "hl"}, "is a 'ddqn-discrete' checkpoint, not 'hl'"),
        ({"no_turn_back": True}, "trained without the turn-back rule"),
    ],
)
def test_dqn_fine_tuning_refuses_a_checkpoint_of_another_kind(tmp_path, change, message):
    trained = train_dqn(
        _chain_cfg(tmp_path / "a", total_steps=100, learning_starts=50),
        Chain(),
        DEFAULT_SPEC,
        torch.ones(8),
        3,
        False,
    )
    cfg = _chain_cfg(tmp_path / "b", init_from=str(trained), **change)
    with pytest.raises(ValueError, match=message):
        train_dqn(cfg, Chain(), DEFAULT_SPEC, torch.ones(8), 3, False)


def test_dqn_explores_and_acts_greedily_within_the_turn_back_rule():
    """The exploring policy every collector runs (in process, on Ray actors): with
    ``no_turn_back`` neither a random nor a greedy action turns right back after a turn."""
    from types import SimpleNamespace

    from pew_runtime.contract.navigation import turn_back_mask
    from training.rl.dqn import DQNExplorer

    spec = DEFAULT_SPEC
    n_grid, n_actions = spec.subgoals.n_grid, spec.subgoals.n_actions
    last = np.arange(n_grid, n_actions).repeat(50)  # after each turn, 50 times
    allowed = turn_back_mask(last, spec)
    assert not allowed.all()

    class PrefersTurningBack(torch.nn.Module):
        def forward(self, obs):
            return torch.from_numpy(np.where(allowed, 0.0, 1.0).astype(np.float32))

    env = SimpleNamespace(last_action=last)
    obs = np.zeros((len(last), 3), dtype=np.float32)
    rows = np.arange(len(last))
    for eps, rule in ((1.0, True), (0.0, True), (0.0, False)):
        cfg = DQNConfig(no_turn_back=rule, eps_start=eps, eps_end=eps)
        act = DQNExplorer(cfg, spec, n_actions, PrefersTurningBack())
        actions = act(obs, 0, np.random.default_rng(0), env)
        # without the rule the greedy action is the forbidden one: the check can fail
        assert bool(allowed[rows, actions].all()) is rule, (eps, rule)
