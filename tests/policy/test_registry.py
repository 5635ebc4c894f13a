"""One registry of policy specs for the evaluator, the collector and the server."""
import jax
import numpy as np
import pytest

from urbanvla_jax.data import collect
from urbanvla_jax.policy import Policy, PrivilegedPolicy, registry
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import expert as expert_lib


def test_named_specs_make_their_policies():
    assert isinstance(registry.make_policy("route_follower"), Policy)
    assert not isinstance(registry.make_policy("route_follower"), PrivilegedPolicy)
    assert isinstance(registry.make_policy("expert"), PrivilegedPolicy)
    assert isinstance(registry.make_policy("noisy_expert"), PrivilegedPolicy)


@pytest.mark.parametrize("bad", ["random", "checkpoint:", "bundle:", "ckpt:/tmp/x", "drifting_expert"])
def test_unknown_specs_list_the_valid_ones(bad):
    with pytest.raises(ValueError, match=r"policy: expected one of \('expert', 'noisy_expert', 'route_follower'"):
        registry.make_policy(bad)


def test_the_collector_takes_the_registry_and_its_own_drifting_expert():
    assert collect.POLICIES == registry.POLICIES + ("drifting_expert",)
    for spec in ("route_follower", "bundle:/some/dir", "checkpoint:/a/run", "drifting_expert"):
        assert collect.CollectConfig(out="x", policy=spec).policy == spec
    with pytest.raises(ValueError, match="policy: expected one of"):
        collect.CollectConfig(out="x", policy="bundle:")


def test_perturb_plan_by_hand():
    plan = np.zeros((4, 3), np.float32)
    plan[:, 0] = 1.5 * np.arange(1, 5)                          # straight on at 1.5 m a decision
    rng = np.random.default_rng(5)
    draws = np.random.default_rng(5)
    gate, lateral, yaw = draws.random(), draws.normal(0.0, 0.6), draws.normal(0.0, 0.3)
    assert gate < 1.0
    out = expert_lib.perturb_plan(plan, rng, prob=1.0, lateral_m=0.6, yaw_rad=0.3)
    ramp = np.array([1.0, 2.0, 3.0, 4.0])           # decisions: waypoint 1 swerves by one draw
    np.testing.assert_allclose(out[:, 0], plan[:, 0])
    np.testing.assert_allclose(out[:, 1], lateral * ramp, rtol=1e-6)
    np.testing.assert_allclose(out[:, 2], yaw * ramp, rtol=1e-6)
    assert expert_lib.perturb_plan(plan, np.random.default_rng(5), prob=0.0, lateral_m=0.6, yaw_rad=0.3) is plan
    spin = np.zeros((4, 3), np.float32)
    spin[:, 2] = 0.6                                            # turning in place: never swerved
    assert expert_lib.perturb_plan(spin, np.random.default_rng(5), prob=1.0, lateral_m=0.6, yaw_rad=0.3) is spin


def test_noisy_expert_swerves_the_experts_plan_reproducibly():
    config = env_lib.EnvConfig(render=False)
    params = env_lib.make_params(config, [3, 4])
    _, obs = env_lib.batch_reset(params, jax.vmap(jax.random.key)(np.array([3, 4], np.uint32)))
    expert = expert_lib.ExpertPolicy()
    expert.bind(params)
    plan = np.asarray(expert(obs))

    def drive(seed):
        noisy = expert_lib.NoisyExpertPolicy(prob=1.0, seed=seed)
        noisy.bind(params)
        noisy.reset(2)
        return noisy(obs)

    first = drive(0)
    np.testing.assert_array_equal(first, drive(0))
    assert not np.allclose(first, drive(1))
    np.testing.assert_allclose(first[:, :, 0], plan[:, :, 0])           # forward progress untouched
    assert np.all(np.abs(first[:, -1, 1] - plan[:, -1, 1]) > 0)         # swerved sideways at the end
