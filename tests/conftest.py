"""Test-wide setup: 8 host CPU devices so that mesh tests run on one machine; a tiny run's
checkpoint and an observation batch shared by the policy, serving and deployment tests.

The flag must be set before JAX initialises its backends, hence at import time
of the first conftest.
"""
import os

_FLAG = "--xla_force_host_platform_device_count=8"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Many tests compile the same tiny programs from different jit objects: a persistent compilation
# cache for the whole test run compiles each once (a fresh folder per run, so nothing stale is reused).
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import tempfile

    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="urbanvla-test-xla-")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

# Imported after the flags above: JAX reads them when it first initialises.
import math
import types

import jax
import numpy as np
import pytest

from urbanvla_jax.keys import OBSERVATION_KEYS
from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.policy.transforms import InputSpec
from urbanvla_jax.runs.checkpointer import Checkpointer
from urbanvla_jax.serving import actuators, server
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, sft


def _save_run(workdir, config, task, rng_seed: int, params_fn=None, step: int = 2):
    """One checkpoint of ``task`` written as the training loop writes it; returns the state."""
    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
    state = init(jax.random.key(rng_seed))
    if params_fn is not None:
        state = state.replace(params=params_fn(state.params, mesh))
    checkpointer = Checkpointer(workdir, async_save=False)
    loop.save_checkpoint(checkpointer, task, step, state, None, config_lib.to_json(config))
    checkpointer.close()
    return state


@pytest.fixture(scope="session")
def sft_run(tmp_path_factory):
    """(workdir, config, state) of a tiny SFT run with one checkpoint (random params)."""
    workdir = tmp_path_factory.mktemp("sft_run")
    config = config_lib.load_config("configs/sft.py:tiny")
    state = _save_run(workdir, config, sft.make_task(config, make_data=lambda: None), rng_seed=123)
    return workdir, config, state


@pytest.fixture(scope="module")
def served(sft_run):
    """The tiny run's policy behind a real server on a free localhost port (batch 1)."""
    thread = server.PolicyServer(policy_checkpoint.load_policy(sft_run[0]), name="checkpoint:tiny",
                                 port=0, max_batch=1).start_in_thread()
    yield thread
    thread.stop()


class ObservedPolicy:
    """A policy that hands each observation to ``policy`` and keeps (observation fields,
    trajectory) in ``seen``: what another compute path must answer decision by decision."""

    def __init__(self, policy):
        self.policy, self.seen = policy, []

    def reset(self, batch_size):
        self.policy.reset(batch_size)

    def __call__(self, observation):
        trajectory = np.asarray(self.policy(observation))
        self.seen.append(({k: np.asarray(getattr(observation, k)) for k in OBSERVATION_KEYS}, trajectory))
        return trajectory


@pytest.fixture
def input_spec():
    """``input_spec(**fields)``: an ``InputSpec`` of a four-camera simulator rig (T 4, 64x64, 160
    tokens, the paper's roadbook read as a token, 8 waypoints) with ``fields`` replaced."""
    def make(**fields):
        base = dict(num_frames=4, frame_stride=1, decision_dt_s=0.5, image_size=(64, 64),
                    azimuths=(0.0, math.pi / 2, math.pi, -math.pi / 2), num_cameras=4, max_tokens=160,
                    roadbook_horizon_m=40.0, roadbook_step_m=2.0, roadbook_token=True, num_waypoints=8,
                    trajectory_scale=(1.0, 1.0, 1.0))
        return InputSpec(**{**base, **fields})
    return make


def straight_route_observation(batch: int, seed: int = 0):
    """Four random 64x64 cameras and a straight nav-app route 30 m ahead of the agent, heading +x."""
    rng = np.random.default_rng(seed)
    route = np.zeros((batch, 16, 2))
    route[:, :, 0] = np.linspace(0.0, 30.0, 16)
    return types.SimpleNamespace(
        images=rng.integers(0, 256, (batch, 4, 64, 64, 3), dtype=np.uint8),
        gnss_pose=np.zeros((batch, 3)),
        nav_route=route,
        nav_route_len=np.full((batch,), 16),
    )


@pytest.fixture
def observation():
    return straight_route_observation


@pytest.fixture
def save_run():
    return _save_run


@pytest.fixture
def install_actuator(tmp_path, monkeypatch):
    """``install_actuator(name, source)``: a real installed distribution, its module ``source`` and
    a dist-info on ``sys.path``, declaring ``name = name:Base`` in the actuators' entry-point group."""
    def install(name: str, source: str) -> None:
        (tmp_path / f"{name}.py").write_text(source)
        info = tmp_path / f"{name}-1.0.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
        (info / "entry_points.txt").write_text(f"[{actuators.ENTRY_POINT_GROUP}]\n{name} = {name}:Base\n")
        monkeypatch.syspath_prepend(str(tmp_path))
    return install
