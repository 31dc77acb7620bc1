"""The attention observation (``neighbour_mask=True``): the k-nearest block, then one mask value per slot (1 an
aircraft, 0 padding), then the own features, in every FreeFlight env; what NeighbourAttentionExtractor reads."""

import freeflight
import numpy as np
import pytest
import torch as th
from freeflight.observation import observation_blocks
from freeflight.pilots import HeuristicPilot

from sb3_safedqn import SafeDQN
from sb3_safedqn.attacks import FGSM, Always, VecAttack
from sb3_safedqn.common.neighbour_attention import NeighbourAttentionExtractor

K = 4

ENVS = {
    "single": lambda **kw: freeflight.FreeFlightEnv(**kw),
    "vec": lambda **kw: freeflight.FreeFlightVecEnv(3, **kw),
    "parallel": lambda **kw: freeflight.parallel_env(n_aircraft=3, **kw),
    "multi_vec": lambda **kw: freeflight.FreeFlightMultiAgentVecEnv(2, 3, **kw),
}


def space_of(env):
    return env.observation_space("aircraft_0") if callable(env.observation_space) else env.observation_space


@pytest.mark.parametrize("kind", sorted(ENVS))
@pytest.mark.parametrize("relative", [False, True])
def test_the_space_holds_the_mask_between_the_neighbours_and_the_own_features(kind, relative):
    plain, masked = (space_of(ENVS[kind](k_neighbors=K, relative_positions=relative, neighbour_mask=m)) for m in (False, True))
    assert plain.shape == (4 * K + 8,) and masked.shape == (5 * K + 8,)
    assert np.array_equal(masked.low[4 * K : 5 * K], np.zeros(K)) and np.array_equal(masked.high[4 * K : 5 * K], np.ones(K))
    for bound in ("low", "high"):  # the other features keep their bounds
        whole, new = getattr(plain, bound), getattr(masked, bound)
        assert np.array_equal(new[: 4 * K], whole[: 4 * K]) and np.array_equal(new[5 * K :], whole[4 * K :])


def test_the_single_env_masks_the_repeated_farthest_intruder():
    plain, masked = (freeflight.FreeFlightEnv(n_routes=(1, 6), k_neighbors=K, neighbour_mask=m) for m in (False, True))
    counts = set()
    rng = np.random.default_rng(0)
    for seed in range(12):
        options = {"n_routes": 1 + seed % 6}
        a, _ = plain.reset(seed=seed, options=options)
        b, _ = masked.reset(seed=seed, options=options)
        for _ in range(30):
            n = plain.scenario.n_routes
            counts.add(min(n, K))
            assert np.array_equal(b[: 4 * K], a[: 4 * K]) and np.array_equal(b[5 * K :], a[4 * K :])
            assert b[4 * K : 5 * K].tolist() == [1.0] * min(n, K) + [0.0] * (K - min(n, K))
            action = int(rng.integers(9))
            a, _, done, truncated, _ = plain.step(action)
            b, *_ = masked.step(action)
            if done or truncated:
                break
    assert counts == {1, 2, 3, 4}  # padded and full observations both seen


def test_a_global_observation_shows_every_slot():
    obs, _ = freeflight.FreeFlightEnv(n_routes=5, observation="global", neighbour_mask=True).reset(seed=0)
    assert obs.shape == (5 * 5 + 8,) and np.all(obs[20:25] == 1.0)


def test_the_multi_agent_mask_counts_the_others_in_the_air():
    """Padding where fewer others than k are in the air, as the aircraft land (an aircraft alone sees its
    phantom, all masked); the rest of the observation is the plain one, step for step."""
    kwargs = dict(k_neighbors=K, n_routes=0, max_steps=600, action_repeat=5, noise=0.0)
    with pytest.warns(UserWarning):
        plain = freeflight.FreeFlightMultiAgentVecEnv(4, 3, respawn=False, **kwargs)
    with pytest.warns(UserWarning):
        masked = freeflight.FreeFlightMultiAgentVecEnv(4, 3, respawn=False, neighbour_mask=True, **kwargs)
    plain.seed(5)
    masked.seed(5)
    a, b = plain.reset(), masked.reset()
    pilot = HeuristicPilot(K, neighbour_mask=True)
    seen = set()
    for _ in range(120):
        others, mask, own = observation_blocks(b, K, True)
        assert np.array_equal(others.reshape(len(b), -1), a[:, : 4 * K]) and np.array_equal(own, a[:, 4 * K :])
        alive = masked.alive.reshape(4, 3)
        count = (alive.sum(axis=1, keepdims=True) - alive).reshape(-1)  # the others in the air
        flying = masked.alive
        assert np.array_equal(mask[flying], (np.arange(K)[None, :] < count[flying, None]).astype(np.float32))
        seen.update(count[flying].tolist())
        actions = pilot.predict(b)[0]
        a, *_ = plain.step(actions)
        b, *_ = masked.step(actions)
    assert seen == {0, 1, 2}
    alone, _ = freeflight.parallel_env(n_aircraft=1, k_neighbors=K, neighbour_mask=True).reset(seed=0)
    assert np.all(alone["aircraft_0"][4 * K : 5 * K] == 0.0)


def test_neighbour_attention_reads_the_layout_and_ignores_padding():
    venv = freeflight.FreeFlightMultiAgentVecEnv(2, 3, k_neighbors=K, neighbour_mask=True, relative_positions=True)
    venv.seed(0)
    obs = venv.reset()
    th.manual_seed(0)
    extractor = NeighbourAttentionExtractor(venv.observation_space, n_neighbours=K, neighbour_dim=4, embed_dim=16)
    assert extractor.own_dim == 8
    neighbours, present, own = extractor.split(th.as_tensor(obs))
    assert np.array_equal(neighbours.numpy(), obs[:, : 4 * K].reshape(-1, K, 4)) and np.array_equal(own.numpy(), obs[:, -8:])
    assert present.numpy().tolist() == [[True, True, False, False]] * 6  # two others each, two padding slots
    weights = extractor.attention(th.as_tensor(obs))
    assert th.all(weights[:, :, 2:] == 0) and th.allclose(weights.sum(dim=2), th.ones(6, 4))


def test_safedqn_with_neighbour_attention_trains_on_dense_airspaces_and_the_attacks_run():
    venv = freeflight.FreeFlightMultiAgentVecEnv(2, 20, k_neighbors=16, neighbour_mask=True, relative_positions=True)
    extractor = dict(n_neighbours=16, neighbour_dim=4, embed_dim=16, n_heads=2)
    policy_kwargs = dict(
        features_extractor_class=NeighbourAttentionExtractor, features_extractor_kwargs=extractor, net_arch=[32]
    )
    model = SafeDQN("MlpPolicy", venv, policy_kwargs=policy_kwargs, learning_starts=120, buffer_size=2_000, batch_size=32,
                    train_freq=1, gradient_steps=1, safety_threshold="mean", seed=0)  # fmt: skip
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(400)
    assert model.num_timesteps == 400 and model.replay_buffer.size() == 10
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    attacked = VecAttack(venv, model, FGSM(0.03), Always(), target="safety", indices=np.arange(2) * 20)
    clean = venv.reset()
    perturbed, hit, _ = attacked.attack(clean)
    moved = np.abs(perturbed - clean)
    assert hit.sum() == 2 and moved[hit][:, : 16 * 4].max() > 0.029 and moved.max() <= 0.03 + 1e-6
    assert np.all(moved[~hit] == 0)  # only aircraft 0 of each airspace is compromised
    assert np.array_equal(perturbed[:, 64:80] > 0.5, clean[:, 64:80] > 0.5)  # no neighbour appears or vanishes
    space = venv.observation_space
    assert np.all(perturbed >= space.low) and np.all(perturbed <= space.high)
    obs, rewards, dones, infos = attacked.step(model.predict(clean, deterministic=True)[0])
    assert obs.shape == clean.shape and len(infos) == venv.num_envs


def test_the_heuristic_pilot_reads_masked_observations():
    plain, masked = (freeflight.FreeFlightVecEnv(8, k_neighbors=K, neighbour_mask=m) for m in (False, True))
    plain.seed(1)
    masked.seed(1)
    a, b = plain.reset(), masked.reset()
    pilot, masked_pilot = HeuristicPilot(K), HeuristicPilot(K, neighbour_mask=True)
    for _ in range(30):
        actions = pilot.predict(a)[0]
        assert np.array_equal(masked_pilot.predict(b)[0], actions)
        a, *_ = plain.step(actions)
        b, *_ = masked.step(actions)
    with pytest.raises(ValueError, match="neighbour_mask=True"):
        masked_pilot.predict(a)
    with pytest.raises(ValueError, match="neighbour_mask"):
        HeuristicPilot(K, neighbour_mask="yes")


@pytest.mark.parametrize("kind", sorted(ENVS))
def test_a_mask_that_is_no_bool_is_refused_by_name(kind):
    with pytest.raises(ValueError, match="neighbour_mask"):
        ENVS[kind](neighbour_mask=1)
