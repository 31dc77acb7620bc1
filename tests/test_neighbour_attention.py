"""NeighbourAttentionExtractor: a set encoder over padded, masked neighbours, for DQN and SafeDQN alike."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_safedqn import SafeDQN
from sb3_safedqn.attacks import FGSM, Always, VecAttack
from sb3_safedqn.common.neighbour_attention import NeighbourAttentionExtractor
from sb3_safedqn.robust import certify

N, D, OWN = 5, 4, 3
SPACE = spaces.Box(-1.0, 1.0, (N * D + N + OWN,), np.float32)


def observation(neighbours: np.ndarray, present: list[bool], own: np.ndarray) -> th.Tensor:
    return th.as_tensor(np.concatenate([neighbours.ravel(), np.array(present, np.float32), own])[None], dtype=th.float32)


@pytest.fixture
def extractor():
    th.manual_seed(0)
    return NeighbourAttentionExtractor(SPACE, n_neighbours=N, neighbour_dim=D, embed_dim=16, n_heads=4)


def test_the_order_of_the_neighbours_and_what_padding_slots_hold_do_not_matter(extractor):
    rng = np.random.default_rng(0)
    neighbours, own = rng.uniform(-1, 1, (N, D)).astype(np.float32), rng.uniform(-1, 1, OWN).astype(np.float32)
    present = [True, True, False, True, False]
    base = extractor(observation(neighbours, present, own))
    order = [3, 0, 4, 1, 2]
    shuffled = extractor(observation(neighbours[order], [present[i] for i in order], own))
    assert th.allclose(base, shuffled, atol=1e-6)
    other_padding = neighbours.copy()
    other_padding[[2, 4]] = rng.uniform(-1, 1, (2, D))
    assert th.allclose(base, extractor(observation(other_padding, present, own)), atol=1e-6)
    weights = extractor.attention(observation(neighbours, present, own))[0]
    assert weights.shape == (4, N) and th.all(weights[:, [2, 4]] == 0)
    assert th.allclose(weights.sum(dim=1), th.ones(4))
    assert extractor.features_dim == 32 and base.shape == (1, 32)


def test_no_neighbour_pools_to_zeros_with_finite_gradients(extractor):
    obs = observation(np.ones((N, D), np.float32), [False] * N, np.zeros(OWN, np.float32)).requires_grad_(True)
    features = extractor(obs)
    assert th.all(features[:, 16:] == 0) and th.isfinite(features).all()
    features.sum().backward()
    assert th.isfinite(obs.grad).all() and th.all(obs.grad[0, : N * D] == 0)


def test_bad_layouts_are_refused_by_name():
    with pytest.raises(ValueError, match="cannot hold 5 neighbours of 4 features"):
        NeighbourAttentionExtractor(spaces.Box(-1, 1, (25,), np.float32), n_neighbours=5, neighbour_dim=4)
    with pytest.raises(ValueError, match="embed_dim must be a multiple of n_heads"):
        NeighbourAttentionExtractor(SPACE, n_neighbours=N, neighbour_dim=D, embed_dim=10, n_heads=4)
    with pytest.raises(ValueError, match="flat Box"):
        NeighbourAttentionExtractor(spaces.Box(-1, 1, (2, 14), np.float32), n_neighbours=2, neighbour_dim=4)


class NeighbourEnv(gym.Env):
    """Up to N neighbours at random positions, some absent; the safety part is -1 when the nearest present
    neighbour is within 0.2 of the ownship and the action is 0 ('keep going'), the goal part 0.1 for action 0."""

    observation_space = SPACE
    action_space = spaces.Discrete(3)

    def _draw(self):
        self.neighbours = self.np_random.uniform(-1, 1, (N, D)).astype(np.float32)
        self.present = self.np_random.random(N) < 0.6
        self.own = self.np_random.uniform(-1, 1, OWN).astype(np.float32)
        return np.concatenate([self.neighbours.ravel(), self.present.astype(np.float32), self.own])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._draw(), {}

    def step(self, action):
        distance = np.linalg.norm(self.neighbours[:, :2] - self.own[:2], axis=1)
        danger = bool((distance[self.present] < 0.4).any())
        safety = -1.0 if danger and int(action) == 0 else 0.0
        goal = 0.1 if int(action) == 0 else 0.0
        self.t += 1
        info = {"safety_reward": safety, "is_collision": safety < 0, "is_success": False, "is_conflict": danger}
        return self._draw(), goal + safety, False, self.t >= 20, info


@pytest.mark.parametrize("cls", [DQN, SafeDQN])
def test_dqn_and_safedqn_train_with_it_and_the_attacks_reach_its_inputs(cls):
    kwargs = dict(
        features_extractor_class=NeighbourAttentionExtractor,
        features_extractor_kwargs=dict(n_neighbours=N, neighbour_dim=D, embed_dim=16, n_heads=2),
        net_arch=[32],
    )
    model = cls("MlpPolicy", NeighbourEnv(), policy_kwargs=kwargs, learning_starts=50, buffer_size=1000, batch_size=16, seed=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(300)
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    attacked = VecAttack(DummyVecEnv([NeighbourEnv]), model, FGSM(0.1), Always(),
                         **({"target": "safety"} if cls is SafeDQN else {}))  # fmt: skip
    clean = np.stack([NeighbourEnv().reset(seed=s)[0] for s in range(8)])
    perturbed, hit, _ = attacked.attack(clean)
    moved = np.abs(perturbed - clean)
    assert hit.all() and moved[:, : N * D].max() > 0.09 and moved.max() <= 0.1 + 1e-6  # gradients reach the neighbours
    assert np.array_equal(perturbed[:, N * D : N * D + N] > 0.5, clean[:, N * D : N * D + N] > 0.5)  # the mask holds
    with pytest.raises(ValueError, match="FlattenExtractor"):
        certify(model, clean, 0.01)
