"""The one rollout loop: outcomes per episode whatever the batch, behaviours as policies."""
import numpy as np

from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import expert as expert_lib
from urbanvla_jax.sim import rollout as rollout_lib

CONFIG = env_lib.EnvConfig(render=False)


def _noisy():
    return expert_lib.NoisyExpertPolicy(prob=1.0, seed=2)


def test_a_noisy_episode_swerves_the_same_in_any_batch():
    together = rollout_lib.run(CONFIG, [3, 4], _noisy(), max_steps=6)
    alone = rollout_lib.run(CONFIG, [4], _noisy(), max_steps=6)
    a, b = together.outcome(1), alone.outcome(0)
    assert a["seed"] == b["seed"] == 4 and a["steps"] == b["steps"] == 6
    assert a["driven_length_m"] == b["driven_length_m"] and a["route_completion"] == b["route_completion"]
    clean = rollout_lib.run(CONFIG, [4], expert_lib.ExpertPolicy(), max_steps=6).outcome(0)
    assert clean["driven_length_m"] != a["driven_length_m"]             # it did swerve


def test_outcomes_count_the_decisions_each_episode_took():
    seen = []
    run = rollout_lib.run(CONFIG, [5, 6], expert_lib.ExpertPolicy(), max_steps=4,
                          on_decision=lambda r, d: seen.append((d.t, d.running.copy(), d.action.shape)))
    assert [t for t, _, _ in seen] == [0, 1, 2, 3] and all(s == (2, 8, 3) for _, _, s in seen)
    for b in range(2):
        outcome = run.outcome(b)
        assert outcome["steps"] == 4 and outcome["contacts"].shape == (4, 3)
        assert outcome["min_pedestrian_distance_m"].shape == (4,)
        assert outcome["success"] == (outcome["route_completion"] > 0.95 and not outcome["out_of_corridor"])
    assert np.all([r.all() for _, r, _ in seen])
