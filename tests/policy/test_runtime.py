"""A runtime policy computes nothing for episodes that are over, and the others' answers stay."""
import numpy as np
import pytest

from tests.conftest import straight_route_observation
from urbanvla_jax.policy.runtime import RuntimePolicy
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import expert as expert_lib
from urbanvla_jax.sim import rollout as rollout_lib
from urbanvla_jax.text.tokenizer import Tokenizer


class RowAct:
    """An act whose row b is a function of row b's inputs alone (its images' mean), recording the
    batch sizes it was called with."""

    def __init__(self):
        self.batches = []

    def __call__(self, inputs):
        self.batches.append(len(inputs["images"]))
        mean = inputs["images"].reshape(len(inputs["images"]), -1).mean(axis=1)
        return np.broadcast_to(mean[:, None, None], (len(mean), 8, 3)).astype(np.float32)


def test_retired_episodes_get_no_compute_and_stand_still(input_spec):
    act = RowAct()
    policy = RuntimePolicy(input_spec(), Tokenizer.default(), act)
    observation = straight_route_observation(5, seed=3)
    policy.reset(5)
    full = policy(observation)
    policy.reset(5)
    policy.retire(np.array([False, True, False, True, False]))
    policy.retire(np.array([False, False, False, True, False]))       # marks accumulate
    some = policy(observation)
    assert act.batches == [5, 4]                  # 3 active rows, padded to the next power of two
    np.testing.assert_array_equal(some[[0, 2, 4]], full[[0, 2, 4]])
    np.testing.assert_array_equal(some[[1, 3]], 0.0)
    policy.retire(np.ones(5, bool))
    np.testing.assert_array_equal(policy(observation), 0.0)
    assert act.batches == [5, 4]
    policy.reset(5)
    policy(observation)
    assert act.batches == [5, 4, 5]               # a reset brings every episode back
    with pytest.raises(ValueError, match=r"retire: expected \(5,\) bool"):
        policy.retire(np.zeros(4, bool))


def test_the_rollout_retires_each_episode_once_it_is_over():
    class Recording(expert_lib.ExpertPolicy):
        def __init__(self):
            super().__init__()
            self.told = []

        def retire(self, over):
            self.told.append(np.asarray(over).copy())

    policy, running = Recording(), []
    run = rollout_lib.run(env_lib.EnvConfig(render=False), [7, 8], policy,
                          on_decision=lambda r, d: running.append(d.running.copy()))
    steps = [run.outcome(b)["steps"] for b in range(2)]
    assert steps[0] != steps[1]                   # one episode ends before the other
    assert len(policy.told) == len(running) == max(steps)
    for t, over in enumerate(policy.told):
        np.testing.assert_array_equal(over, [t + 1 >= s for s in steps])
