"""A loaded policy names what it is (``RuntimePolicy.source``), and the server's metadata says so."""
import json

from urbanvla_jax import export as export_cli
from urbanvla_jax.policy import bundle as bundle_lib
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.pytree import content_sha256
from urbanvla_jax.serving import server as server_lib


def test_a_checkpoint_policy_names_its_run_and_step(sft_run):
    workdir = sft_run[0]
    policy = policy_checkpoint.load_policy(workdir)
    assert policy.source == {"kind": "checkpoint", "run": str(workdir), "step": 2,    # conftest saves step 2
                             "sha256": content_sha256(policy.params)}


def test_a_bundle_names_its_manifest_digest_run_and_step(sft_run, tmp_path):
    workdir = sft_run[0]
    out = tmp_path / "bundle"
    export_cli.main(["--workdir", str(workdir), "--out", str(out), "--batch", "1"])
    policy = bundle_lib.load_bundle(out, check_example=False)
    digest = json.loads((out / "bundle.json").read_text())["bundle_sha256"]
    assert digest == bundle_lib.manifest_sha256(json.loads((out / "bundle.json").read_text()))
    assert policy.source == {"kind": "bundle", "path": str(out.resolve()), "bundle_sha256": digest, "sha256": digest,
                             "step": 2, "run": str(workdir)}
    metadata = server_lib.PolicyServer(policy, name=f"bundle:{out}").metadata()
    assert metadata["model"] == policy.source and metadata["protocol"] == 2
    assert metadata["input_spec"] == policy.spec.to_dict()
    assert json.loads((out / "bundle.json").read_text())["files"].keys() >= {"params.safetensors", "tokenizer.json"}
