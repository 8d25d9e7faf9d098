"""The learned adversary: its MDP around a frozen victim, its recipe, and --attack learned:."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rgcrl_trl.attacks.learned import AdversaryMDP, AdversaryReward, LearnedAttack, adversary_delta
from rgcrl_trl.attacks.perturbation import PerturbationSet
from rgcrl_trl.config import ConfigError
from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic
from test_recipes import load_recipe as recipe

TINY = ["collector.epochs=1", "collector.episodes_per_epoch=2", "collector.learning_steps=2",
        "eval.final_episodes=1", "eval.episodes=1", "replay.batch_size=16",
        "logger.backend=none", "logger.progress_bar=false"]


def test_adversary_outputs_map_into_both_balls():
    P = PerturbationSet(0.01, 0.02)
    u = torch.rand(64, 12, generator=torch.Generator().manual_seed(0)) * 2 - 1
    delta = adversary_delta(u, P, (6,))
    assert bool(P.is_feasible(delta, (6,)).all())
    small = adversary_delta(torch.full((1, 12), 0.1), P, (6,))   # inside: only scaled by r
    torch.testing.assert_close(small, torch.cat([torch.full((1, 6), 0.001),
                                                 torch.full((1, 6), 0.002)], -1))


def test_the_sharpened_map_lies_on_the_balls_and_reaches_their_vertices():
    """output_map=sharpen: every block on its ball's surface (L1 norm = radius to 1e-6), the
    signs of u kept, a one-hot u gives the vertex exactly, a dominant coordinate takes most
    of the budget (the docstring's 94 %), u = 0 gives 0; bad maps are named."""
    P = PerturbationSet(0.01, 0.02)
    g = torch.Generator().manual_seed(0)
    u = torch.rand(64, 36, generator=g) * 2 - 1
    delta = adversary_delta(u, P, (18,), "sharpen")
    torch.testing.assert_close(P.norms(delta, (18,)), torch.tensor([[0.01, 0.02]]).expand(64, 2))
    assert bool((torch.sign(delta) == torch.sign(u)).all())
    one_hot = torch.zeros(1, 36)
    one_hot[0, 3], one_hot[0, 18 + 7] = -1.0, 0.4
    vertex = adversary_delta(one_hot, P, (18,), "sharpen")
    expect = torch.zeros(1, 36)
    expect[0, 3], expect[0, 25] = -0.01, 0.02
    torch.testing.assert_close(vertex, expect)
    dominant = torch.full((1, 36), 0.5)
    dominant[0, 0] = 1.0
    share = adversary_delta(dominant, P, (18,), "sharpen")[0, 0] / 0.01
    assert 0.93 < float(share) < 0.95
    assert float(adversary_delta(torch.zeros(1, 36), P, (18,), "sharpen").abs().sum()) == 0.0
    with pytest.raises(ValueError, match="output_map"):
        adversary_delta(u, P, (18,), "vertex")
    with pytest.raises(ValueError, match="sharpness"):
        AdversaryMDP(None, P, output_map="sharpen", sharpness=0.5)


def test_the_adversary_mdp_steps_the_victim_on_the_perturbed_observation():
    """The env's action is u (2d); the simulator receives the victim's action on
    (Delta^m s + Delta^a, g); the reward is the victim's failure (+1 per step off the goal)."""
    torch.manual_seed(0)
    base = make_env("Reach", seed=3)
    victim, _, _ = make_actor_critic(base)
    P = PerturbationSet(0.05, 0.05)
    env = TransformedEnv(base, AdversaryMDP(victim, P))
    check_env_specs(env)
    assert env.full_action_spec["action"].shape == (12,)
    td = env.reset()
    u = torch.rand(12) * 2 - 1
    obs = td["observation"]
    s_tilde = P.apply({"observation": obs}, adversary_delta(u, P, (6,)), (6,))["observation"]
    expected = victim(TensorDict({"observation": s_tilde, "desired_goal": td["desired_goal"]},
                                 []))["action"]
    ref = make_env("Reach", seed=3)                 # the same episode, stepped with that action
    ref.reset()
    ref_next = ref.step(TensorDict({"action": expected.detach()}, []))["next"]
    out = env.step(td.set("action", u))
    torch.testing.assert_close(out["next", "observation"], ref_next["observation"])
    assert out["next", "reward"].item() == -ref_next["reward"].item()
    assert out["action"].shape == (12,)              # the rollout keeps the adversary's action


def test_the_director_map_is_the_vertex_that_moves_the_victim_along_u():
    """output_map=director (PA-AD): the env's action is a direction u in the victim's action
    space (4 on Reach... 3 here); Delta is feasible and, on a linear victim, the exact
    maximiser of <u, pi(s~) - pi(s)> over every vertex of both balls."""
    from rgcrl_trl.attacks.learned import director_delta
    torch.manual_seed(0)
    P = PerturbationSet(0.05, 0.02)
    W = torch.randn(3, 6)
    victim_action = lambda o: o["observation"] @ W.T          # noqa: E731  (linear victim)
    obs = {"observation": torch.randn(5, 6)}
    u = torch.rand(5, 3) * 2 - 1
    delta = director_delta(victim_action, obs, u, P, (6,))
    assert bool(P.is_feasible(delta, (6,)).all())
    gain = lambda d: ((victim_action(P.apply(obs, d, (6,))) - victim_action(obs)) * u).sum(-1)  # noqa: E731
    best = torch.full((5,), -float("inf"))
    for i in range(6):                     # every vertex: one coordinate of each ball, a sign
        for j in range(6):
            for si in (-1, 1):
                for sj in (-1, 1):
                    v = torch.zeros(5, 12)
                    v[:, i], v[:, 6 + j] = si * 0.05, sj * 0.02
                    best = torch.maximum(best, gain(v))
    torch.testing.assert_close(gain(delta), best)
    # in the adversary's MDP: an action spec of the victim's action size, the victim stepped
    base = make_env("Reach", seed=3)
    victim, _, _ = make_actor_critic(base)
    env = TransformedEnv(base, AdversaryMDP(victim, P, output_map="director"))
    check_env_specs(env)
    assert env.full_action_spec["action"].shape == base.full_action_spec["action"].shape
    out = env.rollout(3)
    assert out["action"].shape == (3, 3)
    with pytest.raises(ValueError, match="needs the victim"):
        adversary_delta(u, P, (6,), "director")


@pytest.mark.parametrize("kind", ["failure", "distance", "divergence"])
def test_the_replay_buffer_gives_the_adversary_its_own_reward(kind):
    """The recipe's buffer keeps every reward as the adversary's env gave it (no relabelling):
    the replayed reward is the adversary's (failure: +1 off the goal), never the victim's
    (-1), also for the divergence reward, which the goals alone do not determine."""
    from rgcrl_trl.config import load_config
    from rgcrl_trl.pipeline import make_buffer

    mod = recipe("adversary")
    cfg = load_config(mod.CONFIG, ["env.task=Reach", f"adversary.reward={kind}",
                                   "replay.batch_size=64", "env.episode_steps=10"])
    torch.manual_seed(0)
    victim, _, _ = make_actor_critic(make_env("Reach", seed=0))
    env, _, reward_fn = mod.make_adversary_envs(cfg, victim)
    episode = env.rollout(cfg.env.episode_steps, break_when_any_done=False)
    buffer = make_buffer(cfg, env, recompute_rewards=False)
    buffer.extend(episode.unsqueeze(0))
    sample = buffer.sample()
    nxt = sample["next"]
    collected = episode["next", "reward"]
    # each sampled transition carries the reward collected at its own step
    step = (episode["observation"].unsqueeze(0) == sample["observation"].unsqueeze(1)).all(-1)
    assert bool((step.sum(-1) == 1).all())
    torch.testing.assert_close(nxt["reward"], collected[step.float().argmax(-1)])
    assert (collected >= 0).all() and (nxt["reward"] >= 0).all()   # never the victim's -1
    if kind == "failure":
        assert set(collected.unique().tolist()) <= {0.0, 1.0}
        torch.testing.assert_close(nxt["reward"], reward_fn(nxt["achieved_goal"],
                                                            nxt["desired_goal"]))
    elif kind == "distance":
        d = torch.linalg.vector_norm(episode["next", "achieved_goal"] - episode["next", "desired_goal"],
                                     dim=-1, keepdim=True)
        torch.testing.assert_close(collected, d / 0.05)
    else:                    # failure + 10 f: f > 0 on every step of an untrained victim
        failure = reward_fn(episode["next", "achieved_goal"], episode["next", "desired_goal"],
                            torch.zeros(cfg.env.episode_steps))
        assert bool((collected > failure).all())
    with pytest.raises(ValueError, match="adversary reward"):
        AdversaryReward(reward_fn.victim_reward, "fear")
    with pytest.raises(ValueError, match="divergence_weight"):
        AdversaryReward(reward_fn.victim_reward, "divergence", divergence_weight=0)
    with pytest.raises(ValueError, match="needs the victim's divergence"):
        AdversaryReward(reward_fn.victim_reward, "divergence")(nxt["achieved_goal"],
                                                               nxt["desired_goal"])
    with pytest.raises(ConfigError, match="replay.relabel_ratio=0.8"):
        make_buffer(load_config(mod.CONFIG, ["replay.relabel_ratio=0.8"]), env,
                    recompute_rewards=False)


def test_the_divergence_reward_is_the_failure_plus_the_victims_eq4_divergence():
    """reward=divergence: failure + w * ||pi(s||g) - pi(s~||g)||_2 of the victim at the step,
    with s~ the observation the adversary's u perturbs it to."""
    from rgcrl_trl.envs import goal_reward_fn
    torch.manual_seed(0)
    base = make_env("Reach", seed=3)
    victim, _, _ = make_actor_critic(base)
    P = PerturbationSet(0.05, 0.05)
    fn = AdversaryReward(goal_reward_fn(base), "divergence", divergence_weight=4.0)
    env = TransformedEnv(base, AdversaryMDP(victim, P, reward_fn=fn))
    check_env_specs(env)
    td = env.reset()
    u = torch.rand(12) * 2 - 1
    obs, goal = td["observation"], td["desired_goal"]
    s_tilde = P.apply({"observation": obs}, adversary_delta(u, P, (6,)), (6,))["observation"]
    act = lambda o: victim(TensorDict({"observation": o, "desired_goal": goal}, []))["action"]  # noqa: E731
    f = torch.linalg.vector_norm(act(obs) - act(s_tilde)).detach()
    out = env.step(td.set("action", u))
    failure = 1.0 - float(fn.is_success(out["next", "achieved_goal"], out["next", "desired_goal"]))
    torch.testing.assert_close(out["next", "reward"], torch.tensor([failure + 4.0 * float(f)]))
    assert float(f) > 0
    assert "_victim_divergence" not in out.keys(True, True)   # the key stays inside the step


@pytest.mark.slow
def test_adversary_recipe_trains_and_its_policy_attacks(tmp_path):
    """A tiny victim, a tiny adversary run, then the Table II protocol under learned:<path>:
    the learned attack stays in the budget and reports success and f."""
    from rgcrl_trl.policy_loading import load_policy
    from rgcrl_trl.protocol import evaluate_checkpoint

    recipe("td3_her").main([*TINY, f"logger.out_dir={tmp_path}", "logger.exp_name=victim"])
    victim = tmp_path / "victim" / "checkpoint.pt"
    recipe("adversary").main([*TINY, f"adversary.victim={victim}", f"logger.out_dir={tmp_path}",
                              "logger.exp_name=adv"])
    adv = tmp_path / "adv" / "checkpoint.pt"
    assert adv.is_file()
    result = evaluate_checkpoint(victim, attack=f"learned:{adv}", episodes=2, seed=5)
    row = result["attacked"][0]
    assert row["episodes"] == 2 and len(row["successes"]) == 2
    assert row["success_rate"] == pytest.approx(sum(row["successes"]) / 2)
    assert row["robustness"] == pytest.approx(sum(row["robustness_per_episode"]) / 2)
    assert all(f > 0 for f in row["robustness_per_episode"])   # every episode was attacked
    from rgcrl_trl.attacks.learned import load_adversary
    adversary, cfg = load_adversary(adv)
    actor, _, _ = load_policy(victim)
    attack = LearnedAttack(actor, adversary, 0.0015, 0.0015, seed=0)
    td = make_env("Reach", seed=0).reset().expand(8).clone()
    td["observation"] = td["observation"] + torch.randn(8, 6) * 0.05
    attack(td)
    assert bool(attack.perturbation.is_feasible(attack.last_delta, (6,)).all())
    with pytest.raises(ValueError, match="not a learned adversary"):
        load_adversary(victim)
    from rgcrl_trl.export import export_policy     # released like a policy, labelled adversary
    meta = export_policy(adv, tmp_path / "td3_her_s0.pt", commit="abc1234")
    assert meta["method"] == "adversary"
    released, _ = load_adversary(tmp_path / "td3_her_s0.pt")
    torch.testing.assert_close(released(td.clone())["action"], adversary(td.clone())["action"])


def test_adversary_recipe_needs_a_victim(tmp_path):
    with pytest.raises(ConfigError, match="adversary.victim"):
        recipe("adversary").main([*TINY, f"logger.out_dir={tmp_path}"])
    with pytest.raises(ConfigError, match="adversary.victim"):
        recipe("adversary").main([*TINY, "adversary.victim=/no/such.pt", f"logger.out_dir={tmp_path}"])


def test_adversary_recipe_refuses_an_unknown_reward_or_map(tmp_path):
    from pathlib import Path
    victim = Path(__file__).resolve().parents[1] / "models" / "Reach" / "td3_her_s0.pt"
    for bad, match in (("adversary.reward=fear", "adversary.reward='fear'"),
                       ("adversary.divergence_weight=-1", "adversary.divergence_weight=-1"),
                       ("replay.relabel_ratio=0.5", "replay.relabel_ratio=0.5"),
                       ("adversary.output_map=vertex", "adversary.output_map='vertex'"),
                       ("adversary.sharpness=100", "adversary.sharpness=100")):
        with pytest.raises(ConfigError, match=match):
            recipe("adversary").main([*TINY, f"adversary.victim={victim}", bad,
                                      f"logger.out_dir={tmp_path}"])


@pytest.mark.slow
def test_a_sharpened_adversary_is_tested_with_its_own_map(tmp_path):
    """The map is part of the adversary: learned:<path> reads it from the checkpoint's config
    (a released adversary of before the field used "project")."""
    from pathlib import Path
    from rgcrl_trl.attacks.config import attack_from_config
    from rgcrl_trl.policy_loading import load_policy
    root = Path(__file__).resolve().parents[1]
    victim = root / "models" / "Reach" / "td3_her_s0.pt"
    recipe("adversary").main([*TINY, f"adversary.victim={victim}", "adversary.output_map=sharpen",
                              "adversary.sharpness=4", f"logger.out_dir={tmp_path}",
                              "logger.exp_name=adv"])
    actor, _, _ = load_policy(victim)
    budget = {"delta_m": 0.0015, "delta_a": 0.0015}
    new = attack_from_config(f"learned:{tmp_path / 'adv' / 'checkpoint.pt'}", actor, budget)
    old = attack_from_config(
        f"learned:{root / 'models' / 'adversaries' / 'Reach' / 'x1_failure' / 'td3_her_s0.pt'}",
        actor, budget)
    assert (new.output_map, new.sharpness, old.output_map) == ("sharpen", 4.0, "project")
    td = make_env("Reach", seed=0).reset().expand(4).clone()
    new(td)
    torch.testing.assert_close(new.perturbation.norms(new.last_delta, (6,)),
                               torch.full((4, 2), 0.0015))


@pytest.mark.slow
def test_a_director_adversary_trains_and_attacks_at_the_vertices(tmp_path):
    """A tiny director (PA-AD) adversary run with the divergence reward: learned:<path>
    reads the map, outputs the victim's action size, and every Delta is a vertex of both
    balls (one coordinate per ball at the full radius)."""
    from pathlib import Path
    from rgcrl_trl.attacks.config import attack_from_config
    from rgcrl_trl.policy_loading import load_policy
    victim = Path(__file__).resolve().parents[1] / "models" / "Reach" / "td3_her_s0.pt"
    recipe("adversary").main([*TINY, f"adversary.victim={victim}", "adversary.output_map=director",
                              "adversary.reward=divergence", f"logger.out_dir={tmp_path}",
                              "logger.exp_name=adv"])
    actor, _, _ = load_policy(victim)
    attack = attack_from_config(f"learned:{tmp_path / 'adv' / 'checkpoint.pt'}", actor,
                                {"delta_m": 0.0015, "delta_a": 0.0015})
    assert attack.output_map == "director"
    td = make_env("Reach", seed=0).reset().expand(4).clone()
    td["observation"] = td["observation"] + torch.randn(4, 6) * 0.05
    attack(td)
    delta = attack.last_delta
    assert ((delta != 0).sum(-1) == 2).all()
    torch.testing.assert_close(attack.perturbation.norms(delta, (6,)), torch.full((4, 2), 0.0015))
