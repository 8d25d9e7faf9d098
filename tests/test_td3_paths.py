"""GoalConditionedTD3Loss beyond a flat batch of the project's networks: it gives TorchRL's
TD3Loss numbers on a batch with two leading dims and with priority weights and loss masks,
one critic's values are that critic's row, and the networks the stacked path does not
recognise (a module without ``.module``, a project actor beside a foreign critic, a project
net whose MLP holds another layer) go through their TensorDict modules, which receive the
batch's batch size."""
import pytest
import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.objectives import TD3Loss

from golden_learning_steps import TASK, batch, build
from rgcrl_trl.envs import make_env
from rgcrl_trl.models import GoalConditionedActorNet

ATOL, RTOL = 1e-5, 1e-4


@pytest.fixture(scope="module")
def env():
    return make_env(TASK, seed=0)


class Recording(TensorDictModuleBase):
    """A TensorDict module with no ``.module`` attribute around one of the project's nets,
    recording the batch size of every TensorDict it is called on."""

    def __init__(self, module):
        super().__init__()
        self.net = module.module
        self.in_keys, self.out_keys = list(module.in_keys), list(module.out_keys)
        self.seen = []

    def forward(self, td):
        self.seen.append(tuple(td.batch_size))
        return td.set(self.out_keys[0], self.net(*(td.get(k) for k in self.in_keys)))


def losses(loss, td, seed=0):
    torch.manual_seed(seed)
    return loss(td.clone())


def assert_same_losses(a, b, msg=""):
    for key in ("loss_qvalue", "loss_actor"):
        torch.testing.assert_close(a[key], b[key], rtol=RTOL, atol=ATOL, msg=f"{msg} {key}")


@pytest.mark.parametrize("wrap", [None, Recording], ids=["stacked", "module"])
def test_a_batch_with_two_leading_dims_gives_torchrls_and_the_flat_batchs_losses(env, wrap):
    ours, ref = build(env, "td3", wrap=wrap)[0], build(env, "td3", td3_loss=TD3Loss,
                                                     wrap=wrap)[0]
    assert (ours.stacked_networks() is None) == (wrap is not None)
    flat = batch(env, 3)
    square = flat.reshape(4, -1)
    got = losses(ours, square)
    assert_same_losses(got, losses(ref, square), "against TD3Loss")
    assert_same_losses(got, losses(ours, flat), "against the flat batch")
    assert got["pred_value"].shape == (2, *square.shape)


def test_module_path_hands_its_modules_the_batchs_batch_size(env):
    loss = build(env, "td3", wrap=Recording)[0]
    assert loss.stacked_networks() is None
    for td in (batch(env, 1), batch(env, 1).reshape(2, -1)):
        actor, critic = loss.actor_network, loss.qvalue_network
        actor.seen.clear()
        critic.seen.clear()
        loss(td)
        assert set(actor.seen) == {tuple(td.batch_size)}
        assert set(critic.seen) == {tuple(td.batch_size)}
        assert len(critic.seen) == 2 + 2 + 1        # target twins, current twins, actor's Q_1


@pytest.mark.parametrize("foreign", ["critic", "actor"])
def test_one_project_network_beside_a_foreign_one_takes_the_module_path(env, foreign):
    def wrap(module):
        is_actor = "action" in module.out_keys
        return Recording(module) if is_actor == (foreign == "actor") else module

    fast, mixed = build(env, "td3")[0], build(env, "td3", wrap=wrap)[0]
    assert fast.stacked_networks() is not None and mixed.stacked_networks() is None
    for k in range(2):
        assert_same_losses(losses(mixed, batch(env, k), k), losses(fast, batch(env, k), k),
                           f"foreign {foreign}, batch {k}")


def test_project_nets_with_another_layer_in_their_mlp_take_the_module_path(env):
    """An MLP with a layer the stacked path cannot evaluate (here an identity dropout)
    falls back to the module, with the same numbers."""
    def wrap(module):
        net = module.module
        layers = list(net.mlp.children())
        net.mlp = nn.Sequential(*layers[:1], nn.Dropout(0.0), *layers[1:])
        return module

    fast, other = build(env, "td3")[0], build(env, "td3", wrap=wrap)[0]
    assert isinstance(other.actor_network.module, GoalConditionedActorNet)
    assert other.stacked_networks() is None
    assert_same_losses(losses(other, batch(env, 2)), losses(fast, batch(env, 2)))


@pytest.mark.parametrize("wrap", [None, Recording], ids=["stacked", "module"])
def test_one_critics_values_are_that_critics_row(env, wrap):
    loss = build(env, "td3", wrap=wrap)[0]
    td = batch(env, 4)
    obs, goal = loss.normalize(td["observation"], td["desired_goal"])
    action = td["action"]
    both = loss.q_values(obs, goal, action)
    assert both.shape == (2, td.shape[0])
    assert not torch.allclose(both[0], both[1])             # two different critics
    for z in range(2):
        torch.testing.assert_close(loss.q_values(obs, goal, action, index=z), both[z])


@pytest.mark.parametrize("wrap", [None, Recording], ids=["stacked", "module"])
def test_priority_weights_and_loss_masks_reduce_as_in_torchrls_td3loss(env, wrap):
    ours, ref = build(env, "td3", wrap=wrap)[0], build(env, "td3", td3_loss=TD3Loss,
                                                     wrap=wrap)[0]
    td = batch(env, 5)
    n = td.shape[0]
    g = torch.Generator().manual_seed(5)
    plain = losses(ours, td)
    for extra in ({"priority_weight": torch.rand(n, generator=g) * 2},
                  {"shifted_valid": torch.rand(n, 1, generator=g) < 0.6}):
        weighted = td.clone().update(extra)
        got = losses(ours, weighted)
        assert_same_losses(got, losses(ref, weighted), f"{list(extra)} against TD3Loss")
        for key in ("loss_qvalue", "loss_actor"):
            assert not torch.allclose(got[key], plain[key]), (list(extra), key)

