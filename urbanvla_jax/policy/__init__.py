"""The deployable policy: ``Policy`` protocol, input transforms, checkpoint and bundle loading.

Light on purpose: importing this package (or ``policy.bundle``) pulls in jax, numpy, opencv,
safetensors and tokenizers, not flax, the model or the training code, so a robot or server runs
an exported bundle with no more. ``policy.registry.make_policy(spec)`` builds any policy by name; ``policy.checkpoint``
(the model, flax) and ``policy.export`` are imported where needed.
"""
from urbanvla_jax.policy.bundle import BundleError, BundlePolicy, load_bundle
from urbanvla_jax.policy.protocol import Policy, PrivilegedPolicy
from urbanvla_jax.policy.transforms import InputSpec

__all__ = ["BundleError", "BundlePolicy", "InputSpec", "Policy", "PrivilegedPolicy", "load_bundle"]
