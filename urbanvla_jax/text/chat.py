"""Chat formats: how an instruction is wrapped for the language model it goes to.

A base model fine-tuned from a chat checkpoint expects its prompts in the turns it was trained on.
The model's sequence is ``[prefix][visual blocks][instruction + suffix][action]``: ``prefix`` opens
the conversation and the user's turn, so that the camera tokens sit inside that turn as in LLaVA-
style models; ``suffix`` closes the turn and opens the assistant's, whose first position is the
action token (or a VideoQA answer).

* ``none``: the text as it is (the presets trained from scratch, the bundled tokenizer);
* ``chatml``: Qwen2's ChatML with its default system turn,
  ``<|im_start|>system\\nYou are a helpful assistant.<|im_end|>\\n<|im_start|>user\\n`` ...
  ``<|im_end|>\\n<|im_start|>assistant\\n``.

Formats are named here, never read from a checkpoint's template (nothing from a file is run).
"""
from __future__ import annotations

import dataclasses

from urbanvla_jax.text.tokenizer import IM_END_TOKEN, IM_START_TOKEN


@dataclasses.dataclass(frozen=True)
class ChatFormat:
    """``prefix`` before the visual blocks, ``suffix`` after the instruction text."""

    name: str
    prefix: str
    suffix: str


CHAT_FORMATS = {
    "none": ChatFormat("none", "", ""),
    "chatml": ChatFormat(
        "chatml",
        f"{IM_START_TOKEN}system\nYou are a helpful assistant.{IM_END_TOKEN}\n{IM_START_TOKEN}user\n",
        f"{IM_END_TOKEN}\n{IM_START_TOKEN}assistant\n",
    ),
}


def get(name: str) -> ChatFormat:
    """The format called ``name``; ``ValueError`` listing the valid names otherwise."""
    if name not in CHAT_FORMATS:
        raise ValueError(f"chat_format: expected one of {sorted(CHAT_FORMATS)}, got {name!r}")
    return CHAT_FORMATS[name]
