"""Every policy by name, one list for the evaluator, the data collector and the server.

    expert            the privileged planner (reads the episode's params; simulator only)
    noisy_expert      the expert's plan, swerved on a fraction of decisions (DART-style)
    route_follower    blind pure pursuit of the nav-app route (the no-camera baseline)
    checkpoint:DIR    the newest checkpoint of training run DIR
    bundle:DIR        an exported policy bundle (``python -m urbanvla_jax.export``)
    remote:URL        a running policy server (``python -m urbanvla_jax.serve``) at ws://HOST:PORT,
                      one connection per episode; its token from ``$URBANVLA_SERVE_TOKEN``
"""
from __future__ import annotations

import os

from urbanvla_jax.policy import bundle, checkpoint
from urbanvla_jax.policy.protocol import Policy
from urbanvla_jax.serving.client import TOKEN_ENV, RemotePolicy
from urbanvla_jax.sim import expert as expert_lib
from urbanvla_jax.sim import scene as scene_lib
from urbanvla_jax.sim.route_follower import RouteFollower

POLICIES = ("expert", "noisy_expert", "route_follower", "checkpoint:DIR", "bundle:DIR", "remote:URL")
NAMED = POLICIES[:3]
LEARNED = ("checkpoint:", "bundle:")       # a learned policy computed in this process
PREFIXES = (*LEARNED, "remote:")
# A simulated episode waits for its server without a robot's deadline: the budget of one reply.
REMOTE_TIMEOUT_S = 60.0


def check_spec(spec: str, *, field: str = "policy", extra: tuple[str, ...] = ()) -> str:
    """``spec`` when it names a policy (or one of ``extra``); else a ``ValueError`` listing them."""
    if spec in NAMED + extra or any(spec.startswith(p) and len(spec) > len(p) for p in PREFIXES):
        return spec
    raise ValueError(f"{field}: expected one of {POLICIES + extra}, got {spec!r}")


def make_policy(spec: str, *, num_waypoints: int = 8, seed: int = 0, check_example: bool = True) -> Policy:
    """The policy named by ``spec`` (``POLICIES``). ``num_waypoints``: N of the simulator
    policies' trajectories; ``seed``: the noisy expert's swerves; ``check_example``: a bundle's
    example is run at load (``bundle.load_bundle``)."""
    check_spec(spec)
    if spec == "expert":
        return expert_lib.ExpertPolicy(num_waypoints=num_waypoints)
    if spec == "noisy_expert":
        return expert_lib.NoisyExpertPolicy(num_waypoints=num_waypoints, seed=seed)
    if spec == "route_follower":
        return RouteFollower(num_waypoints=num_waypoints)
    if spec.startswith("remote:"):
        return RemotePolicy(spec[len("remote:"):], token=os.environ.get(TOKEN_ENV) or None, timeout_s=REMOTE_TIMEOUT_S)
    learned = checkpoint.load_policy(spec[len("checkpoint:"):]) if spec.startswith("checkpoint:") else \
        bundle.load_bundle(spec[len("bundle:"):], check_example=check_example)
    # An oracle-perception policy reads the simulator's privileged scene (sim.scene).
    return scene_lib.SceneObserved(learned) if learned.spec.scene_features else learned
