"""Loading a checkpoint's policy reads its params alone: peak memory ~ the params, not + two Adam moments."""
import dataclasses
import json
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from urbanvla_jax.models import presets
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.runs.checkpointer import Checkpointer
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import recipe

VOCAB = 393_216          # tiny preset with a 100 MB embedding table: the params are mostly it

MEASURE = textwrap.dedent("""
    import json, sys
    import jax
    from urbanvla_jax.runs.checkpointer import Checkpointer
    from urbanvla_jax.policy import checkpoint as policy_checkpoint

    def rss_kib(field):
        for line in open("/proc/self/status"):
            if line.startswith(field):
                return int(line.split()[1])

    workdir, item = sys.argv[1], sys.argv[2]
    record, step = policy_checkpoint.read_record(workdir)
    abstract = policy_checkpoint.abstract_params(record.model)
    if item == "state":
        abstract = {"params": abstract, "opt_state": {"mu": abstract, "nu": abstract}}
    checkpointer = Checkpointer(workdir, read_only=True, async_save=False)
    before = rss_kib("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")                          # reset the peak (VmHWM) to the current RSS
    restored = checkpointer.restore_item(step, item, abstract)
    jax.block_until_ready(restored)
    print(json.dumps({"peak_increase_bytes": (rss_kib("VmHWM") - before) * 1024}))
""")


@pytest.fixture(scope="module")
def big_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("big_vocab_run")
    tiny = presets.tiny()
    model = dataclasses.replace(tiny, llm=dataclasses.replace(tiny.llm, vocab_size=VOCAB))
    config = config_lib.load_config("configs/sft.py:tiny")
    record = policy_checkpoint.PolicyRecord.create(model, recipe.input_spec(config, model),
                                                  recipe.policy_record(config, model).tokenizer())
    params = jax.tree.map(lambda a: jnp.full(a.shape, 0.5, a.dtype), policy_checkpoint.abstract_params(model))
    moments = {"mu": jax.tree.map(jnp.copy, params), "nu": jax.tree.map(jnp.copy, params)}
    checkpointer = Checkpointer(workdir, async_save=False)
    checkpointer.save(1, {"params": params, "opt_state": moments}, None, config_lib.to_json(config),
                      params=params, policy=record.to_json(), force=True)
    checkpointer.close()
    return workdir, sum(x.nbytes for x in jax.tree.leaves(params))


def _peak_increase(workdir, item) -> int:
    run = subprocess.run([sys.executable, "-c", MEASURE, str(workdir), item], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])["peak_increase_bytes"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
def test_policy_params_restore_peaks_near_the_params_size(big_run):
    workdir, params_bytes = big_run
    assert params_bytes > 95e6
    params_only = _peak_increase(workdir, "params")
    whole_state = _peak_increase(workdir, "state")
    # orbax reads each array into a host buffer and copies it onto the device: while the one
    # large embedding table is read, it is there twice (measured 2.09x here).
    assert 0.8 * params_bytes < params_only < 2.3 * params_bytes, (params_only, params_bytes)
    # The same measurement sees the two moments when the whole train state is read (5.1-6.1x).
    assert whole_state > 5.0 * params_bytes, (whole_state, params_bytes)
    # The params are a third of the whole state's arrays; half leaves room for the allocator's
    # run-to-run variation (0.34-0.41 measured on a busy machine).
    np.testing.assert_array_less(params_only, 0.5 * whole_state)
