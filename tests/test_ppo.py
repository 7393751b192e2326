"""PPO pieces with hand-computed numbers."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from physhmr.training.config import PPOConfig  # noqa: E402
from physhmr.training.ppo import PPO, ActorCritic, RunningNorm, compute_gae, mlp, mlp_widths, widen_mlp_state  # noqa: E402


def test_gae_hand_computed():
    # T=3, one env, gamma=0.5, lam=0.5; episode ends (real termination) after step 1.
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [1.0], [2.0]])
    d = torch.tensor([[0.0], [1.0], [0.0]])
    last = torch.tensor([4.0])
    ret, adv = compute_gae(r, v, d, last, gamma=0.5, lam=0.5)
    # t=2: delta = 3 + 0.5*4 - 2 = 3            adv2 = 3
    # t=1: delta = 2 + 0 - 1 = 1 (terminal)     adv1 = 1
    # t=0: delta = 1 + 0.5*1.0 - 0.5 = 1.0      adv0 = 1 + 0.25*1 = 1.25
    np.testing.assert_allclose(adv[:, 0].numpy(), [1.25, 1.0, 3.0])
    np.testing.assert_allclose(ret[:, 0].numpy(), [1.75, 2.0, 5.0])


def test_time_out_bootstraps_value():
    cfg = PPOConfig(horizon=1, gamma=0.9)
    m = ActorCritic(3, 2, cfg)
    p = PPO(m, cfg, num_envs=2, obs_dim=3, act_dim=2)
    obs = torch.zeros(2, 3)
    term = torch.ones(2, 3)
    a, lp, v = p.act(obs)
    rew = torch.tensor([1.0, 1.0])
    done = torch.tensor([True, True])
    tout = torch.tensor([True, False])  # env 0 timed out, env 1 truly terminated
    p.process_env_step(obs, a, lp, v, rew, done, tout, term)
    with torch.no_grad():
        vT = m.value(term[:1])[0]
    assert float(p.storage.rewards[0, 0]) == pytest.approx(1.0 + 0.9 * float(vT), rel=1e-6)
    assert float(p.storage.rewards[0, 1]) == pytest.approx(1.0)


@pytest.mark.parametrize("critic_obs_dim", [None, 7])
def test_batched_values_equal_per_step_values(critic_obs_dim):
    """act(value=False) defers the critic to compute_returns: the same values, time-out bootstraps,
    returns and advantages as evaluating it at every step (asymmetric critic too)."""
    cfg = PPOConfig(horizon=6, gamma=0.9, actor_hidden=[16], critic_hidden=[16])
    torch.manual_seed(0)
    m = ActorCritic(5, 2, cfg, critic_obs_dim=critic_obs_dim)
    gen = torch.Generator().manual_seed(1)
    steps = []
    for t in range(cfg.horizon):
        o = torch.randn(4, 5, generator=gen)
        c = torch.randn(4, 7, generator=gen) if critic_obs_dim else None
        term = torch.randn(4, 5, generator=gen)
        tc = torch.randn(4, 7, generator=gen) if critic_obs_dim else None
        tout = torch.rand(4, generator=gen) < 0.4
        done = tout | (torch.rand(4, generator=gen) < 0.2)
        steps.append((o, c, term, tc, torch.randn(4, generator=gen), done, tout))
    last = torch.randn(4, 5, generator=gen)
    last_c = torch.randn(4, 7, generator=gen) if critic_obs_dim else None
    assert any(s[6].any() for s in steps)
    out = []
    for per_step in (True, False):
        p = PPO(m, cfg, num_envs=4, obs_dim=5, act_dim=2, critic_obs_dim=critic_obs_dim)
        torch.manual_seed(2)
        for o, c, term, tc, r, done, tout in steps:
            a, lp, v = p.act(o, c, value=per_step)
            assert (v is None) != per_step
            p.process_env_step(o, a, lp, v, r, done, tout, term, critic_obs=c, terminal_critic_obs=tc)
        p.compute_returns(last, last_c)
        s = p.storage
        out.append([x.clone() for x in (s.values, s.rewards, s.returns, s.advantages, s.actions)])
    for a, b in zip(*out):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # mixing the two ways within one rollout is refused
    p = PPO(m, cfg, num_envs=4, obs_dim=5, act_dim=2, critic_obs_dim=critic_obs_dim)
    o, c, term, tc, r, done, tout = steps[0]
    a, lp, v = p.act(o, c)
    p.process_env_step(o, a, lp, v, r, done, tout, term, critic_obs=c, terminal_critic_obs=tc)
    with pytest.raises(ValueError, match="every step"):
        p.process_env_step(o, a, lp, None, r, done, tout, term, critic_obs=c, terminal_critic_obs=tc)


def test_running_norm_matches_numpy():
    rng = np.random.default_rng(0)
    n = RunningNorm(4, clip=100.0, eps=0.0)
    xs = [rng.normal(3.0, 2.0, (50, 4)) for _ in range(5)]
    for x in xs:
        n.update(torch.from_numpy(x))
    allx = np.concatenate(xs)
    np.testing.assert_allclose(n.mean.numpy(), allx.mean(0), rtol=1e-4)
    np.testing.assert_allclose(n.var.numpy(), allx.var(0), rtol=1e-3)
    y = n(torch.from_numpy(allx[:3]).float()).numpy()
    np.testing.assert_allclose(y, (allx[:3] - allx.mean(0)) / allx.std(0), rtol=1e-3, atol=1e-3)


def test_update_improves_a_bandit():
    """A 1-step task whose reward is -(a - 0.5)^2: PPO must move the mean action toward 0.5."""
    torch.manual_seed(0)
    cfg = PPOConfig(horizon=8, epochs=4, minibatches=2, log_std=-1.0, lr=3e-3, desired_kl=0.0,
                    actor_hidden=[16], critic_hidden=[16])
    m = ActorCritic(2, 1, cfg)
    p = PPO(m, cfg, num_envs=32, obs_dim=2, act_dim=1)
    obs = torch.ones(32, 2)
    start = float(m.act_mean(obs[:1]).detach())
    for _ in range(30):
        for _ in range(cfg.horizon):
            a, lp, v = p.act(obs)
            r = -((a[:, 0] - 0.5) ** 2)
            p.process_env_step(obs, a, lp, v, r, torch.ones(32, dtype=torch.bool), torch.zeros(32, dtype=torch.bool), obs)
        p.compute_returns(obs)
        p.update()
    end = float(m.act_mean(obs[:1]).detach())
    assert abs(end - 0.5) < 0.5 * abs(start - 0.5)


@pytest.mark.parametrize("critic_obs_dim", [None, 9])
def test_bf16_critic_close_to_float32_and_learns(critic_obs_dim):
    """ppo.critic_bf16: the same critic weights give values within bf16 rounding of float32's, the
    parameters and their gradients stay float32, the actor's log-probs are untouched, and the value
    loss falls under PPO updates as it does in float32."""
    from physhmr.training.ppo import bf16_native
    if not bf16_native():
        pytest.skip("this CPU has no native bfloat16 matrix products (the option would only warn here)")
    torch.manual_seed(0)
    cfg32 = PPOConfig(horizon=8, actor_hidden=[64, 32], critic_hidden=[64, 32], lr=1e-3, desired_kl=0.0,
                      critic_warmup_iters=0)
    cfg16 = PPOConfig(**{**cfg32.__dict__, "critic_bf16": True})
    m32 = ActorCritic(12, 3, cfg32, critic_obs_dim=critic_obs_dim)
    m16 = ActorCritic(12, 3, cfg16, critic_obs_dim=critic_obs_dim)
    m16.load_state_dict(m32.state_dict())
    x = torch.randn(256, 12)
    c = torch.randn(256, critic_obs_dim) if critic_obs_dim else None
    with torch.no_grad():
        v32, v16 = m32.value_normalized(x, c), m16.value_normalized(x, c)
        assert v16.dtype == torch.float32
        assert torch.allclose(v16, v32, atol=0.02 * float(v32.abs().max()) + 1e-3)
        assert not torch.equal(v16, v32)  # it did run in bf16
        a = torch.randn(256, 3)
        assert torch.equal(m16(x, a, c)[0], m32(x, a, c)[0])  # actor log-probs: float32, identical
    # learning: regress values onto a fixed function of the observations through PPO.update
    seen = c if c is not None else x  # what the critic observes
    target = (seen[:, :3].sum(-1) * 2.0 + 1.0).reshape(8, 32)
    losses = {}
    for name, cfg, m in (("fp32", cfg32, m32), ("bf16", cfg16, m16)):
        p = PPO(m, cfg, num_envs=32, obs_dim=12, act_dim=3, critic_obs_dim=critic_obs_dim)
        gen = torch.Generator().manual_seed(0)
        first = last = None
        for it in range(60):
            for t in range(cfg.horizon):
                o = x[t * 32:(t + 1) * 32]
                co = c[t * 32:(t + 1) * 32] if c is not None else None
                act, lp, v = p.act(o, co)
                p.process_env_step(o, act, lp, v, target[t], torch.ones(32, dtype=torch.bool),
                                   torch.zeros(32, dtype=torch.bool), o, co, co)
            p.compute_returns(x[:32], c[:32] if c is not None else None)
            logs = p.update(generator=gen, policy_frozen=True)
            first = logs["loss/value"] if first is None else first
            last = logs["loss/value"]
        assert all(q.dtype == torch.float32 for q in m.parameters())
        losses[name] = (first, last)
    for name, (first, last) in losses.items():
        assert last < 0.05 * first, (name, first, last)
    assert losses["bf16"][1] < 3.0 * losses["fp32"][1] + 1e-3


def test_fused_adam_survives_an_old_checkpoint_and_matches_plain_adam():
    """make_adam uses the fused kernel; loading an optimiser state saved by plain Adam keeps it fused,
    and the fused update equals the plain one up to float rounding."""
    import copy

    from physhmr.training.ppo import load_adam_state, make_adam
    torch.manual_seed(0)
    net = torch.nn.Linear(6, 3)
    ref = torch.nn.Linear(6, 3)
    ref.load_state_dict(net.state_dict())
    plain = torch.optim.Adam(ref.parameters(), lr=1e-2)
    fused = make_adam(net.parameters(), 1e-2)
    x = torch.randn(32, 6)
    for _ in range(3):  # a few plain steps, then hand the state over as a resume would
        plain.zero_grad()
        ref(x).pow(2).mean().backward()
        plain.step()
    net.load_state_dict(ref.state_dict())
    load_adam_state(fused, copy.deepcopy(plain.state_dict()))  # as from torch.load: no shared tensors
    assert fused.param_groups[0]["fused"] is True
    for opt, m in ((plain, ref), (fused, net)):
        opt.zero_grad()
        m(x).pow(2).mean().backward()
        opt.step()
    for a, b in zip(ref.parameters(), net.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        assert not torch.equal(a, torch.zeros_like(a))


def test_widening_an_mlp_keeps_its_function_and_lets_the_new_units_learn():
    torch.manual_seed(0)
    net = mlp(7, [5, 3], 4)
    with torch.no_grad():  # (a trained-looking output layer: the default init's would hide nothing)
        net[-1].weight.normal_(0.0, 1.0)
    state = {f"actor.{k}": v for k, v in net.state_dict().items()}
    assert mlp_widths(state, "actor.") == [5, 3]
    wide = widen_mlp_state(state, "actor.", [9, 6], torch.Generator().manual_seed(1))
    assert mlp_widths(wide, "actor.") == [9, 6] and state["actor.0.weight"].shape == (5, 7)  # the input is kept
    big = mlp(7, [9, 6], 4)
    big.load_state_dict({k[len("actor."):]: v for k, v in wide.items()})
    x = torch.randn(32, 7) * 3
    torch.testing.assert_close(big(x), net(x), rtol=0, atol=1e-6)
    # the new units compute something (their incoming weights are drawn) ...
    assert float(wide["actor.0.weight"][5:].abs().min()) > 0 and float(wide["actor.2.weight"][3:].abs().min()) > 0
    # ... and feed nothing yet: new -> old and new -> output are zero, old -> old is the stored net's
    assert not wide["actor.2.weight"][:3, 5:].any() and not wide["actor.4.weight"][:, 3:].any()
    torch.testing.assert_close(wide["actor.2.weight"][:3, :5], state["actor.2.weight"], rtol=0, atol=0)
    # one gradient step reaches the zero weights, so the wider net departs from the narrow one
    loss = big(x).pow(2).mean()
    loss.backward()
    assert float(big[4].weight.grad[:, 3:].abs().sum()) > 0 and float(big[2].weight.grad[:3, 5:].abs().sum()) > 0
    # other keys pass through untouched; narrowing or another depth is refused by name
    extra = dict(state, **{"critic.0.weight": torch.ones(2, 2)})
    assert widen_mlp_state(extra, "actor.", [5, 3])["critic.0.weight"] is extra["critic.0.weight"]
    with pytest.raises(ValueError, match=r"actor: cannot narrow hidden layers \[5, 3\] to \[4, 3\]"):
        widen_mlp_state(state, "actor.", [4, 3])
    with pytest.raises(ValueError, match="depth must stay 2"):
        widen_mlp_state(state, "actor.", [8, 8, 8])
