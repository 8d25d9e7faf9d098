"""HER relabelling on synthetic episodes whose values encode (episode, step)."""
import pytest
import torch
from tensordict import TensorDict

from rgcrl_trl.envs import GoalReward
from rgcrl_trl.her import HERTransform, make_her_replay_buffer

T = 10
THRESH = 0.05
REWARD = GoalReward(THRESH)
ORIGINAL = -7.0  # marker of the original desired goal


def episode(e: int, T: int = T) -> TensorDict:
    """Observation = (e, t); next achieved goal = (e, t + 1, 0); desired goal = (-7, -7, e)."""
    t = torch.arange(T, dtype=torch.float32)
    e_col = torch.full((T,), float(e))
    ag_next = torch.stack([e_col, t + 1, torch.zeros(T)], -1)
    ag = torch.stack([e_col, t, torch.zeros(T)], -1)
    goal = torch.tensor([ORIGINAL, ORIGINAL, float(e)]).expand(T, 3).clone()
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict({
        "observation": torch.stack([e_col, t], -1), "achieved_goal": ag, "desired_goal": goal,
        "action": torch.zeros(T, 2),
        "next": {"observation": torch.stack([e_col, t + 1], -1), "achieved_goal": ag_next,
                 "desired_goal": goal.clone(), "reward": REWARD(ag_next, goal),
                 "done": done, "terminated": torch.zeros(T, 1, dtype=torch.bool),
                 "truncated": done.clone(), "is_success": torch.zeros(T, 1, dtype=torch.bool)},
    }, [T])


def filled(n_episodes, capacity, strategy="future", ratio=0.8, batch=512):
    rb = make_her_replay_buffer(REWARD, episode_length=T, buffer_transitions=capacity * T,
                                batch_size=batch, relabel_ratio=ratio, strategy=strategy)
    for e in range(n_episodes):
        rb.extend(episode(e).unsqueeze(0))
    return rb


def check_batch(s, strategy, live_episodes):
    e, t = s["observation"][:, 0], s["observation"][:, 1]
    assert set(e.long().tolist()) <= set(live_episodes)
    g = s["desired_goal"]
    relabelled = g[:, 0] != ORIGINAL
    # original goals are the episode's own; relabelled ones are achieved goals of the SAME episode
    assert torch.equal(g[~relabelled, 2], e[~relabelled])
    assert torch.equal(g[relabelled, 0], e[relabelled])
    goal_step = g[relabelled, 1]  # achieved goal (e, k) is the state s_k, k in 1..T
    if strategy == "future":  # a state after the transition: k in t+1 .. T
        assert (goal_step >= t[relabelled] + 1).all() and (goal_step <= T).all()
    elif strategy == "final":
        assert (goal_step == T).all()
    else:
        assert ((goal_step >= 1) & (goal_step <= T)).all()
    # next goal equals goal; reward and success recomputed from next achieved goal
    assert torch.equal(s["next", "desired_goal"], g)
    torch.testing.assert_close(s["next", "reward"], REWARD(s["next", "achieved_goal"], g))
    assert torch.equal(s["next", "is_success"], REWARD.is_success(s["next", "achieved_goal"], g))
    # the transition is unchanged: next obs is the step after obs
    assert torch.equal(s["next", "observation"][:, 1], t + 1)
    return relabelled


@pytest.mark.parametrize("strategy", ["future", "final", "episode"])
def test_relabelled_goals_are_achieved_goals_of_the_same_episode(strategy):
    rb = filled(6, capacity=8, strategy=strategy)
    for _ in range(5):
        relabelled = check_batch(rb.sample(), strategy, range(6))
    assert relabelled.any() and (~relabelled).any()


def test_future_covers_all_later_steps_and_rewards_hit():
    rb = filled(3, capacity=8, batch=4096)
    s = rb.sample()
    relabelled = check_batch(s, "future", range(3))
    t = s["observation"][:, 1][relabelled]
    k = s["desired_goal"][:, 1][relabelled]
    # from t = 0, every future state s_1..s_T is drawn
    assert set(k[t == 0].long().tolist()) == set(range(1, T + 1))
    # the goal of the very next state gives reward 0 (success), any other gives -1
    r = s["next", "reward"][relabelled].squeeze(-1)
    assert torch.equal(r == 0, k == t + 1)


def test_relabel_ratio():
    torch.manual_seed(1)
    s = filled(4, capacity=8, ratio=0.8, batch=20000).sample()
    share = (s["desired_goal"][:, 0] != ORIGINAL).float().mean().item()
    assert abs(share - 0.8) < 0.015
    s0 = filled(4, capacity=8, ratio=0.0, batch=2000).sample()
    assert (s0["desired_goal"][:, 0] == ORIGINAL).all()
    s1 = filled(4, capacity=8, ratio=1.0, batch=2000).sample()
    assert (s1["desired_goal"][:, 0] != ORIGINAL).all()
    # the "relabelled" flag says which goals are hindsight goals (RGCAC robust_goals=desired)
    assert torch.equal(s["relabelled"], s["desired_goal"][:, 0] != ORIGINAL)
    assert not s0["relabelled"].any() and s1["relabelled"].all()


def test_without_a_reward_fn_the_stored_rewards_stand():
    """reward_fn=None (no relabelling): every sampled reward and success flag is the one
    written, even one the goals do not determine; refused where goals are relabelled."""
    rb = make_her_replay_buffer(None, episode_length=T, buffer_transitions=4 * T,
                                batch_size=256, relabel_ratio=0.0)
    ep = episode(1)
    ep["next", "reward"] = ep["observation"][:, 1:2] * 0.5          # 0.5 t: not a goal reward
    ep["next", "is_success"] = ep["observation"][:, 1:2] > 4
    rb.extend(ep.unsqueeze(0))
    s = rb.sample()
    torch.testing.assert_close(s["next", "reward"], s["observation"][:, 1:2] * 0.5)
    assert torch.equal(s["next", "is_success"], s["observation"][:, 1:2] > 4)
    with pytest.raises(ValueError, match="needs relabel_ratio=0, got 0.8"):
        HERTransform(None, T, relabel_ratio=0.8)


def test_time_steps_uniform():
    torch.manual_seed(2)
    s = filled(2, capacity=4, batch=20000).sample()
    counts = torch.bincount(s["observation"][:, 1].long(), minlength=T).float()
    assert (counts / counts.sum() - 1 / T).abs().max() < 0.01


def test_wraparound_keeps_episodes_whole():
    rb = filled(23, capacity=5)  # 23 episodes into room for 5: only 18..22 remain
    assert len(rb) == 5
    for _ in range(5):
        check_batch(rb.sample(), "future", range(18, 23))


def test_extend_refuses_non_episodes():
    rb = filled(1, capacity=4)
    with pytest.raises(ValueError, match="whole episodes"):
        rb.extend(episode(1)[:5].unsqueeze(0))
    with pytest.raises(ValueError, match="whole episodes"):
        rb.extend(episode(1))  # a flat [T] batch, not [1, T]
    message = ("HERTransform: an episode ends before its last step; variable-length episodes "
               "are not supported (build the env with terminate_on_success=False and make "
               "the collector's frames_per_batch a multiple of the episode length)")
    for step in (3, T - 2):                     # T - 2: the last step before the final one
        bad = episode(2)
        bad["next", "done"][step] = True
        with pytest.raises(ValueError) as err:
            rb.extend(bad.unsqueeze(0))
        assert str(err.value) == message
    # inv is the same check, for a caller that runs the transform by hand
    her = HERTransform(REWARD, T)
    ep = episode(3).unsqueeze(0)
    assert her.inv(ep) is ep
    with pytest.raises(ValueError, match="ends before its last step"):
        her.inv(bad.unsqueeze(0))


def test_bad_arguments():
    with pytest.raises(ValueError, match="strategy"):
        HERTransform(REWARD, T, strategy="past")
    with pytest.raises(ValueError, match="relabel_ratio"):
        HERTransform(REWARD, T, relabel_ratio=1.5)
    with pytest.raises(ValueError, match="holds no whole episode"):
        make_her_replay_buffer(REWARD, episode_length=50, buffer_transitions=10)


def test_seeded_sampling_repeats():
    def draw():
        torch.manual_seed(3)
        return filled(4, capacity=8).sample()
    a, b = draw(), draw()
    assert torch.equal(a["desired_goal"], b["desired_goal"])
    assert torch.equal(a["observation"], b["observation"])


@pytest.mark.parametrize("strategy", ["future", "final", "episode"])
@pytest.mark.parametrize("n_episodes", [3, 23])   # partly filled; wrapped around
def test_two_step_gather_equals_the_transform_path(strategy, n_episodes):
    """make_her_replay_buffer's two-step gather: same draws, same batch as gathering whole
    episodes and running HERTransform on them."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers import RandomSampler

    from rgcrl_trl.her import HindsightReplayBuffer

    fast = filled(n_episodes, capacity=5, strategy=strategy, batch=300)
    ref = TensorDictReplayBuffer(storage=LazyTensorStorage(5), sampler=RandomSampler(),
                                 batch_size=300, transform=HERTransform(REWARD, T, strategy=strategy))
    for e in range(n_episodes):
        ref.extend(episode(e).unsqueeze(0))
    assert isinstance(fast, HindsightReplayBuffer) and fast._her() is not None
    assert fast._storage.packed is not None   # the one-row-per-step gather is the one tested
    for seed in range(3):
        torch.manual_seed(seed)
        a = ref.sample()
        torch.manual_seed(seed)
        b = fast.sample()
        assert a.batch_size == b.batch_size == torch.Size([300])
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in a.keys(True, True):
            assert torch.equal(a[key], b[key]), key
        assert b["next"].batch_size == torch.Size([300])


def test_her_buffer_falls_back_with_other_transforms():
    from torchrl.envs.transforms import ExcludeTransform

    rb = filled(4, capacity=8)
    rb.append_transform(ExcludeTransform("achieved_goal"))  # a second one: the generic path
    assert rb._her() is None
    s = rb.sample()
    assert "achieved_goal" not in s.keys()
    check_batch(s, "future", range(4))


def _mixed_dtypes(e: int) -> TensorDict:
    ep = episode(e)
    ep["index"] = torch.arange(T) + 100 * e               # int64, no feature dim
    ep["extra"] = torch.full((T, 2, 3), float(e), dtype=torch.float64)  # 2-D feature, 8 bytes
    return ep


def test_row_packed_storage_holds_what_was_written():
    from torchrl.data import LazyTensorStorage

    from rgcrl_trl.packed_storage import RowPackedTensorStorage

    packed, plain = RowPackedTensorStorage(4), LazyTensorStorage(4)
    data = torch.stack([_mixed_dtypes(e) for e in range(6)])      # [6, T]: wraps around
    data.names = [None, "time"]                                   # as the collector writes
    for storage in (packed, plain):
        storage.set(torch.arange(3), data[:3])
        storage.set(torch.tensor([3, 0, 1]), data[3:])
    assert packed.packed is not None and packed.row_bytes % 8 == 0
    a, b = packed._storage, plain._storage
    assert a.batch_size == b.batch_size and a.names == b.names == [None, "time"]
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in b.keys(True, True):
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert torch.equal(a[key], b[key]), key
    flat = torch.tensor([0, T + 3, 3 * T + T - 1])
    rows = packed.gather(flat)
    for key in b.keys(True, True):
        assert torch.equal(rows[key], b[key].flatten(0, 1)[flat]), key


def test_row_packed_storage_falls_back_and_survives_a_state_dict_load():
    from rgcrl_trl.packed_storage import RowPackedTensorStorage

    plain_tensor = RowPackedTensorStorage(4)
    plain_tensor.set(torch.arange(2), torch.ones(2, T))
    assert plain_tensor.packed is None and torch.equal(plain_tensor[:2], torch.ones(2, T))
    with pytest.raises(RuntimeError, match="not packed"):
        plain_tensor.gather(torch.tensor([0]))
    # torchrl's own state_dict into a fresh storage: plain tensors, the HER path falls back
    rb = filled(3, capacity=5)
    fresh = filled(0, capacity=5)
    fresh._storage.load_state_dict(rb._storage.state_dict())
    fresh._writer.load_state_dict(rb._writer.state_dict())
    torch.manual_seed(0)
    a = rb.sample()
    torch.manual_seed(0)
    b = fresh.sample()
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize("strategy", ["future", "final", "episode"])
def test_the_draws_are_the_documented_formulas(strategy):
    """With a seeded generator, (u0, u1, u2) = rand(3, B): t = floor(u0 T); the goal step is
    t + floor(u1 (T - t)) (future), T - 1 (final) or floor(u1 T) (episode); relabelled iff
    u2 < ratio. Worked out here from the same seeded draws, and the global RNG is not used."""
    B = 400
    episodes = torch.stack([episode(e) for e in range(B)])          # one episode per row
    her = HERTransform(REWARD, T, strategy=strategy, relabel_ratio=0.6,
                       generator=torch.Generator().manual_seed(5))
    torch.manual_seed(123)                                          # must not matter
    out = her(episodes.clone())
    u = torch.rand(3, B, generator=torch.Generator().manual_seed(5))
    t = (u[0] * T).long()
    goal_step = {"future": t + (u[1] * (T - t)).long(), "final": torch.full_like(t, T - 1),
                 "episode": (u[1] * T).long()}[strategy]
    relabel = u[2] < 0.6
    assert torch.equal(out["observation"][:, 1].long(), t)
    assert torch.equal(out["relabelled"], relabel)
    # a relabelled goal is ("next", "achieved_goal") at the goal step: (e, goal_step + 1, 0)
    assert torch.equal(out["desired_goal"][relabel, 1].long(), goal_step[relabel] + 1)
    assert torch.equal(out["desired_goal"][~relabel, 0], torch.full(((~relabel).sum(),), ORIGINAL))
    if strategy != "final":                                         # every step is drawn
        assert set(goal_step.tolist()) == set(range(T))
    if strategy == "future":
        assert (goal_step >= t).all()
    torch.manual_seed(0)
    again = HERTransform(REWARD, T, strategy=strategy, relabel_ratio=0.6,
                         generator=torch.Generator().manual_seed(5))(episodes.clone())
    assert torch.equal(again["desired_goal"], out["desired_goal"])
    # each call draws exactly rand(3, B): the second call reads the generator's next 3 B numbers
    second = her(episodes.clone())
    g = torch.Generator().manual_seed(5)
    torch.rand(3, B, generator=g)                                   # the first call's draws
    u2 = torch.rand(3, B, generator=g)
    assert torch.equal(second["observation"][:, 1].long(), (u2[0] * T).long())
    assert torch.equal(second["relabelled"], u2[2] < 0.6)


def test_relabelled_iff_the_draw_is_strictly_below_the_ratio():
    """relabel = u2 < ratio: with the ratio equal to one of the draws (a float32 value, exact
    as a Python float), that transition keeps its goal and every smaller draw is relabelled."""
    B = 8
    episodes = torch.stack([episode(e) for e in range(B)])
    u = torch.rand(3, B, generator=torch.Generator().manual_seed(7))
    ratio = float(u[2].sort().values[B // 2])           # the median draw, exactly
    out = HERTransform(REWARD, T, relabel_ratio=ratio,
                       generator=torch.Generator().manual_seed(7))(episodes)
    assert torch.equal(out["relabelled"], u[2] < ratio)
    assert int(out["relabelled"].sum()) == B // 2       # the draw equal to the ratio: not


def test_forward_keeps_any_leading_shape_and_the_stored_dtypes():
    """[2, 3, T] episodes give [2, 3] transitions; a float64 reward stays float64; a reward
    function without is_success leaves the stored success flag; episodes without a done
    entry are accepted."""
    eps = torch.stack([episode(e) for e in range(6)]).reshape(2, 3, T)
    out = HERTransform(REWARD, T, relabel_ratio=1.0)(eps.clone())
    assert out.shape == (2, 3)
    assert torch.equal(out["desired_goal"][..., 0], out["observation"][..., 0])   # same episode
    ep = episode(0)
    ep["next", "reward"] = ep["next", "reward"].double()
    ep["next", "is_success"] = torch.ones(T, 1, dtype=torch.bool)     # not what the goals say
    plain = lambda ag, g: REWARD(ag, g)  # noqa: E731  (no is_success method)
    out = HERTransform(plain, T, relabel_ratio=1.0)(ep.unsqueeze(0).clone())
    assert out["next", "reward"].dtype == torch.float64
    assert out["next", "is_success"].all()
    out = HERTransform(REWARD, T, relabel_ratio=1.0)(ep.unsqueeze(0).clone())
    torch.testing.assert_close(out["next", "is_success"],
                               REWARD.is_success(out["next", "achieved_goal"], out["desired_goal"]))
    no_done = episode(1).exclude(("next", "done"))
    rb = make_her_replay_buffer(REWARD, episode_length=T, buffer_transitions=4 * T, batch_size=8)
    rb.extend(no_done.unsqueeze(0))
    assert len(rb) == 1


def test_shape_errors_say_what_was_wrong():
    her = HERTransform(REWARD, T)
    with pytest.raises(ValueError, match=r"the sampled batch has batch shape \(3, 5\)"):
        her(torch.stack([episode(0)[:5]] * 3))
    with pytest.raises(ValueError, match=r"the data written has batch shape \(10,\)"):
        make_her_replay_buffer(REWARD, episode_length=T, buffer_transitions=4 * T).extend(
            episode(0))
    for bad in (0, -1, 2.5, None):
        with pytest.raises(ValueError, match="episode_length must be a positive int"):
            HERTransform(REWARD, bad)
    HERTransform(REWARD, 1)


def _nested_episode(e: int) -> TensorDict:
    """episode(e) with the goals, reward and success flag under an "agent" sub-key."""
    ep = episode(e)
    out = TensorDict({"observation": ep["observation"],
                      "next": {"observation": ep["next", "observation"],
                               "done": ep["next", "done"]}}, [T])
    for key in ("achieved_goal", "desired_goal"):
        out["agent", key] = ep[key]
        out["next", "agent", key] = ep["next", key]
    out["next", "agent", "reward"] = ep["next", "reward"]
    out["next", "agent", "is_success"] = torch.ones(T, 1, dtype=torch.bool)   # stale on purpose
    return out


def test_nested_keys_are_relabelled_in_place():
    """Nested keys: the next entries are ("next", "agent", name); the goal, reward and the
    success flag under them are rewritten from the next achieved goal."""
    agent = {f"{k}_key": ("agent", k) for k in ("achieved_goal", "desired_goal", "reward")}
    her = HERTransform(REWARD, T, relabel_ratio=1.0, success_key=("agent", "is_success"),
                       done_key=("agent", "done"), generator=torch.Generator().manual_seed(2),
                       **agent)
    assert her.next_success_key == ("next", "agent", "is_success")
    assert her.next_done_key == ("next", "agent", "done")
    out = her(torch.stack([_nested_episode(e) for e in range(20)]))
    goal, achieved = out["agent", "desired_goal"], out["next", "agent", "achieved_goal"]
    assert torch.equal(out["next", "agent", "desired_goal"], goal)
    assert torch.equal(goal[:, 0], out["observation"][:, 0])                 # same episode
    reached = (achieved - goal).norm(dim=-1, keepdim=True) < THRESH
    assert torch.equal(out["next", "agent", "is_success"], reached)
    assert torch.equal(out["next", "agent", "reward"], -(~reached).float())
    assert reached.any() and (~reached).any()


# ------------------------------------------------------------------ make_her_replay_buffer
def test_buffer_defaults_and_sizes():
    """Defaults: 1e6 transitions (1e6 / T whole episodes), batches of 256; the capacity is
    the whole episodes that fit (buffer_transitions // T); one episode is enough."""
    default = make_her_replay_buffer(REWARD, episode_length=1)
    assert default.storage.max_size == 1_000_000
    default.extend(episode(0, T=1).unsqueeze(0))
    assert default.sample().batch_size == torch.Size([256])
    rb = make_her_replay_buffer(REWARD, episode_length=T, buffer_transitions=4 * T + T // 2,
                                batch_size=32)
    assert rb.storage.max_size == 4
    for e in range(6):                                    # wraps around after 4 episodes
        rb.extend(episode(e).unsqueeze(0))
    assert len(rb) == 4
    check_batch(rb.sample(), "future", range(2, 6))
    one = make_her_replay_buffer(REWARD, episode_length=T, buffer_transitions=T, batch_size=1)
    one.extend(episode(5).unsqueeze(0))
    assert len(one) == 1 and one.sample()["observation"].tolist()[0][0] == 5.0
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError) as err:
            make_her_replay_buffer(REWARD, episode_length=T, batch_size=bad)
        assert str(err.value) == f"batch_size must be a positive int, got {bad!r}"


def test_buffer_passes_its_device_prefetch_and_generator_on():
    assert make_her_replay_buffer(REWARD, episode_length=T, device="meta").storage.device == \
        torch.device("meta")
    rb = make_her_replay_buffer(REWARD, episode_length=T, buffer_transitions=4 * T,
                                batch_size=8, prefetch=2)
    rb.extend(episode(0).unsqueeze(0))
    rb.sample()
    assert rb.stats()["prefetch_queue_size"] == 2         # two batches drawn ahead
    # the HER draws come from the generator: with one stored episode (so the sampler's
    # index is always 0), the batch is the same whatever the global seed
    batches = []
    for global_seed in (0, 1):
        rb = make_her_replay_buffer(REWARD, episode_length=T, buffer_transitions=4 * T,
                                    batch_size=64, generator=torch.Generator().manual_seed(9))
        rb.extend(episode(0).unsqueeze(0))
        torch.manual_seed(global_seed)
        batches.append(rb.sample())
    u = torch.rand(3, 64, generator=torch.Generator().manual_seed(9))
    for b in batches:
        assert torch.equal(b["observation"][:, 1].long(), (u[0] * T).long())
        assert torch.equal(b["relabelled"], u[2] < 0.8)


# ------------------------------------------------------------------ HindsightReplayBuffer
def _her_buffer(**kwargs):
    from torchrl.data import LazyTensorStorage

    from rgcrl_trl.her import HindsightReplayBuffer

    kwargs.setdefault("storage", LazyTensorStorage(5))
    rb = HindsightReplayBuffer(batch_size=64, transform=HERTransform(REWARD, T), **kwargs)
    for e in range(3):
        rb.extend(episode(e).unsqueeze(0))
    return rb


def test_two_step_gather_reads_two_steps_and_one_packed_row_gather():
    """make_her_replay_buffer's sample reads one packed row per sampled transition (one
    gather call) and never the storage's whole-episode get; a plain tensor storage reads the
    two steps key by key and gives the transform path's batch."""
    rb = filled(3, capacity=5, batch=64)
    storage = rb.storage
    calls = {"get": 0, "gather": 0}
    get, gather = storage.get, storage.gather

    def counting(name, fn):
        def wrapped(*args, **kwargs):
            calls[name] += 1
            return fn(*args, **kwargs)
        return wrapped
    storage.get, storage.gather = counting("get", get), counting("gather", gather)
    check_batch(rb.sample(), "future", range(3))
    assert calls == {"get": 0, "gather": 1}
    plain = _her_buffer()
    assert plain._her() is not None and getattr(plain.storage, "packed", None) is None
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    ref = TensorDictReplayBuffer(storage=LazyTensorStorage(5), batch_size=64,
                                 transform=HERTransform(REWARD, T))
    for e in range(3):
        ref.extend(episode(e).unsqueeze(0))
    torch.manual_seed(4)
    a = ref.sample()
    torch.manual_seed(4)
    b = plain.sample()
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


def test_her_buffer_takes_torchrls_path_for_what_the_two_step_gather_skips():
    """A collate function, a sample unit, a writer that tracks generations, a list storage,
    a single transform that is not HER's, or a storage of transitions: TorchRL's own
    sampling, with its effect visible in the batch."""
    from torchrl.data import LazyTensorStorage, ListStorage
    from torchrl.data.replay_buffers.sample_units import SampleUnit
    from torchrl.data.replay_buffers.writers import RoundRobinWriter
    from torchrl.envs.transforms import ExcludeTransform

    from rgcrl_trl.her import HindsightReplayBuffer

    collated = []
    rb = _her_buffer(collate_fn=lambda data: collated.append(data.shape) or data)
    assert rb._her() is None
    check_batch(rb.sample(), "future", range(3))
    assert collated == [torch.Size([64, T])]

    class FirstEpisode(SampleUnit):                      # every anchor -> episode 0
        def expand(self, index, info, storage):
            return torch.zeros_like(index), info
    rb = _her_buffer(sample_unit=FirstEpisode())
    assert rb._her() is None and (rb.sample()["observation"][:, 0] == 0).all()

    rb = _her_buffer(writer=RoundRobinWriter(track_generations=True))
    _, info = rb.sample(return_info=True)
    assert rb._her() is None and "index_generation" in info

    rb = _her_buffer(storage=ListStorage(5))
    assert rb._her() is None
    check_batch(rb.sample(), "future", range(3))

    rb = HindsightReplayBuffer(storage=LazyTensorStorage(8), batch_size=4,
                               transform=ExcludeTransform("action"))
    rb.extend(episode(0))                                  # flat transitions, no HER
    assert rb._her() is None and "action" not in rb.sample().keys()

    with pytest.raises(ValueError, match=r"stores whole episodes of 10 steps; the sampled "
                                         r"batch has batch shape \(64,\)"):
        _her_buffer(storage=LazyTensorStorage(5, ndim=2)).sample()
    with pytest.raises(TypeError):                         # keyword-only, as TorchRL's
        HindsightReplayBuffer(LazyTensorStorage(5))


def test_her_buffer_refuses_an_index_that_is_not_one_dimensional():
    from torchrl.data.replay_buffers import RandomSampler

    class Reshaped(RandomSampler):
        def __init__(self, reshape):
            super().__init__()
            self.reshape = reshape

        def sample(self, storage, batch_size):
            index, info = super().sample(storage, batch_size)
            return self.reshape(index), info
    for reshape, kind in ((lambda i: i[:, None], "Tensor"), (lambda i: (i,), "tuple")):
        rb = _her_buffer(sampler=Reshaped(reshape))
        with pytest.raises(RuntimeError) as err:
            rb.sample()
        assert str(err.value) == (f"HindsightReplayBuffer: the sampler returned an index of "
                                  f"type {kind}; expected a 1-D tensor")
