"""The one simulator rollout: a batch of episodes stepped decision by decision.

Evaluation (``urbanvla_jax.evaluate``), data collection (``data.collect``) and the simulated robot
(``deploy.SimRobot``) all step episodes with ``Rollout`` and read their outcomes from
``Rollout.outcome``; ``run`` drives a whole batch with a policy.

A policy here is anything with ``reset(batch_size)`` and ``__call__(observation) -> (B, N, 3)``
egocentric trajectories (x, y metres, yaw radians); one with ``bind(params)`` is given the
batch's privileged ``EnvParams`` first (the expert and the behaviours built on it), one with
``observe(info)`` is told each decision's outcome (``env.step``'s info, as numpy), and one with
``retire(over)`` is told which episodes are over ((B,) bool; their trajectories are not executed,
so it need not compute them: ``policy.runtime.RuntimePolicy``).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import numpy as np

from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import metrics as metrics_lib


@dataclasses.dataclass(frozen=True)
class Decision:
    """One decision of a batch: ``t`` (decisions before it), the observation it was taken on
    (the env's arrays), and as numpy: the executed trajectory (B, N, 3), the rewards' terms
    (``env.step``), done (B,) bool after it, the env's info, and which episodes were still
    running when it was taken (B,) bool."""

    t: int
    observation: env_lib.Observation
    action: np.ndarray
    rewards: dict
    done: np.ndarray
    info: dict
    running: np.ndarray


class Rollout:
    """A batch of episodes (one per seed) in the simulator, stepped one decision at a time.

    ``obs`` is the current observation batch; ``ended`` (B,) which episodes are over (an ended
    episode stays frozen while the others go on). Per decision it keeps the contacts (B, 4:
    object, pedestrian, building, road), the clearance to the closest pedestrian (B,) metres and
    the invalid-trajectory flags (B,) that the episode outcomes are scored on.
    """

    def __init__(self, config: env_lib.EnvConfig, seeds: Sequence[int]):
        self.config, self.seeds = config, [int(s) for s in seeds]
        self.params = jax.device_put(env_lib.make_params(config, self.seeds))
        keys = jax.vmap(jax.random.key)(np.asarray(self.seeds, np.uint32))
        self.state, self.obs = env_lib.batch_reset(self.params, keys)
        self.horizon = int(np.max(np.asarray(self.params.time_limit)))
        self.ended = np.zeros(len(self.seeds), bool)
        self.t = 0
        self._contacts: list[np.ndarray] = []
        self._clearance: list[np.ndarray] = []
        self._invalid: list[np.ndarray] = []

    def step(self, trajectory) -> Decision:
        """Executes one decision: ``trajectory`` (B, N, 3) egocentric, for every episode."""
        observation, running = self.obs, ~self.ended
        self.state, self.obs, rewards, done, info = env_lib.batch_step(self.params, self.state, trajectory)
        info = jax.tree.map(np.asarray, info)
        self._contacts.append(info["contacts"])
        self._clearance.append(info["min_pedestrian_distance_m"])
        self._invalid.append(info["invalid_action"])
        done = np.asarray(done)
        decision = Decision(self.t, observation, np.asarray(trajectory), jax.tree.map(np.asarray, rewards), done,
                            info, running)
        self.ended = self.ended | done
        self.t += 1
        return decision

    def outcome(self, b: int) -> dict:
        """Episode ``b``'s outcome so far: seed, steps (decisions it took), route_completion,
        reached_goal, out_of_corridor, success (``metrics.succeeded``), driven_length_m and
        reference_length_m metres, nav_noise_m (the nav-app route's noise), contact_steps
        (``env.CONTACT_KINDS`` -> steps), and per decision, cut at its own length: contacts (T, 3)
        object / pedestrian / building, road_steps, min_pedestrian_distance_m (T,) and
        invalid_actions (count)."""
        s, p = self.state, self.params
        steps = int(s.t[b])
        contacts = np.stack([c[b] for c in self._contacts]) if self._contacts else np.zeros((0, 4), bool)
        clearance = np.stack([c[b] for c in self._clearance]) if self._clearance else np.zeros((0,), np.float32)
        invalid = np.stack([v[b] for v in self._invalid]) if self._invalid else np.zeros((0,), bool)
        return dict(**scalar_outcome(s, p, b, self.seeds[b]),
                    contacts=contacts[:steps, :3], road_steps=int(contacts[:steps, 3].sum()),
                    min_pedestrian_distance_m=clearance[:steps], invalid_actions=int(invalid[:steps].sum()))


def scalar_outcome(state: env_lib.EnvState, params: env_lib.EnvParams, b: int, seed: int) -> dict:
    """Episode ``b``'s outcome so far as the batched env's state holds it: seed, steps,
    route_completion, out_of_corridor, reached_goal, success (``metrics.succeeded``),
    driven_length_m and reference_length_m metres, nav_noise_m and contact_steps
    (``env.CONTACT_KINDS`` -> steps)."""
    completion = float(state.progress_m[b] / params.reference_length_m[b])
    out_of_corridor = bool(state.out_of_corridor[b])
    return dict(
        seed=seed, steps=int(state.t[b]), route_completion=completion, out_of_corridor=out_of_corridor,
        reached_goal=bool(state.reached_goal[b]), success=metrics_lib.succeeded(completion, out_of_corridor),
        driven_length_m=float(state.driven_m[b]), reference_length_m=float(params.reference_length_m[b]),
        nav_noise_m=float(params.nav_noise_m[b]),
        contact_steps=dict(zip(env_lib.CONTACT_KINDS, np.asarray(state.contact_steps[b]).tolist())))


def start(policy, rollout: Rollout) -> None:
    """Prepares ``policy`` for the rollout's batch: ``reset``, and ``bind`` of its params."""
    policy.reset(len(rollout.seeds))
    if hasattr(policy, "bind"):
        policy.bind(rollout.params)


def run(config: env_lib.EnvConfig, seeds: Sequence[int], policy, *, max_steps: int = 0,
        on_decision: Callable[[Rollout, Decision], None] | None = None,
        before_decision: Callable[[Rollout], None] | None = None) -> Rollout:
    """Drives the episodes ``seeds`` with ``policy`` until every one is over (or ``max_steps``
    decisions, 0: the horizon); ``before_decision(rollout)`` before each (its ``state`` is the
    one the decision is taken in), ``on_decision(rollout, decision)`` after each. Returns the
    rollout (``outcome(b)`` per episode)."""
    rollout = Rollout(config, seeds)
    start(policy, rollout)
    limit = min(rollout.horizon, max_steps) if max_steps else rollout.horizon
    while rollout.t < limit and not rollout.ended.all():
        if before_decision is not None:
            before_decision(rollout)
        decision = rollout.step(policy(rollout.obs))
        if hasattr(policy, "observe"):
            policy.observe(decision.info)
        if hasattr(policy, "retire"):
            policy.retire(rollout.ended)
        if on_decision is not None:
            on_decision(rollout, decision)
    return rollout
