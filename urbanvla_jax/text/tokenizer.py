"""Text tokenizer: a thin wrapper over HF ``tokenizers`` with the model's special tokens.

Two sources:

* ``Tokenizer.from_file(path)``: a checkpoint's ``tokenizer.json`` (Qwen2's for
  the 7B preset);
* ``Tokenizer.default()``: the small byte-level BPE bundled in the package for
  the ``tiny``/``small`` presets (``default_tokenizer.json``, vocabulary of
  exactly ``DEFAULT_VOCAB_SIZE`` = 2048 tokens including the special tokens),
  trained once on roadbook and VideoQA text by ``train_default_tokenizer.py``.

Special tokens follow Qwen2's conventions so that the same ids mean the same
thing with either source: ``<|endoftext|>`` pads, ``<|im_start|>`` opens a chat
turn and ``<|im_end|>`` closes one and is the end-of-sequence token. The model
adds ``<|action|>`` (its hidden state feeds the action head), ``<|image|>``
(visual-token placeholder) and ``<|indicator|>`` (time/view indicator
placeholder). Whichever of them a tokenizer file lacks is appended after its
last id, in the order of ``SPECIAL_TOKENS``; tokens already present keep their
ids. Special-token strings inside a text are encoded as those tokens.
"""
from __future__ import annotations

import importlib.resources
import os

import numpy as np
import tokenizers

PAD_TOKEN = "<|endoftext|>"
IM_START_TOKEN = "<|im_start|>"
IM_END_TOKEN = "<|im_end|>"
EOS_TOKEN = IM_END_TOKEN
ACTION_TOKEN = "<|action|>"
IMAGE_TOKEN = "<|image|>"
INDICATOR_TOKEN = "<|indicator|>"
SPECIAL_TOKENS = (PAD_TOKEN, IM_START_TOKEN, IM_END_TOKEN, ACTION_TOKEN, IMAGE_TOKEN, INDICATOR_TOKEN)

DEFAULT_VOCAB_SIZE = 2048
DEFAULT_FILE = "default_tokenizer.json"
TRUNCATION = ("error", "right", "left")


class Tokenizer:
    """Encodes text to token ids and back; exposes the special-token ids."""

    def __init__(self, backend: tokenizers.Tokenizer):
        """Wraps a ``tokenizers.Tokenizer``, adding any missing special tokens to it.

        Args:
          backend: the HF tokenizer (modified in place when tokens are missing).
        """
        missing = [t for t in SPECIAL_TOKENS if backend.token_to_id(t) is None]
        self._appended = frozenset(missing)
        if missing:
            backend.add_special_tokens(
                [tokenizers.AddedToken(t, special=True, normalized=False) for t in missing]
            )
        self._backend = backend
        self._ids = {t: backend.token_to_id(t) for t in SPECIAL_TOKENS}

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "Tokenizer":
        """Loads a ``tokenizer.json`` (HF ``tokenizers`` format).

        Raises:
          ValueError: the file does not exist.
        """
        if not os.path.isfile(path):
            raise ValueError(f"path must be an existing tokenizer.json file, got {str(path)!r}")
        try:
            return cls(tokenizers.Tokenizer.from_file(os.fspath(path)))
        except Exception as e:  # noqa: BLE001 -- tokenizers raises its own exception type
            raise ValueError(f"{path}: not a readable tokenizer.json ({e})") from None

    @classmethod
    def from_json(cls, text: str) -> "Tokenizer":
        """A tokenizer from the text of a ``tokenizer.json`` (as runs and bundles store it)."""
        return cls(tokenizers.Tokenizer.from_str(text))

    def to_json(self) -> str:
        """The ``tokenizer.json`` text of this tokenizer (special tokens included)."""
        return self._backend.to_str()

    @classmethod
    def default(cls) -> "Tokenizer":
        """The bundled 2048-token byte-level BPE for the embedded presets."""
        resource = importlib.resources.files(__package__).joinpath(DEFAULT_FILE)
        return cls(tokenizers.Tokenizer.from_str(resource.read_text(encoding="utf-8")))

    @property
    def backend(self) -> tokenizers.Tokenizer:
        """The underlying HF tokenizer."""
        return self._backend

    @property
    def vocab_size(self) -> int:
        """Number of token ids, special tokens included (ids are 0 .. vocab_size - 1).

        A model's embedding table needs at least this many rows (Qwen2
        checkpoints have a few unused rows beyond their tokenizer's ids).
        """
        return self._backend.get_vocab_size(with_added_tokens=True)

    @property
    def pad_id(self) -> int:
        return self._ids[PAD_TOKEN]

    @property
    def eos_id(self) -> int:
        return self._ids[EOS_TOKEN]

    @property
    def im_start_id(self) -> int:
        return self._ids[IM_START_TOKEN]

    @property
    def im_end_id(self) -> int:
        return self._ids[IM_END_TOKEN]

    @property
    def action_id(self) -> int:
        return self._ids[ACTION_TOKEN]

    @property
    def image_id(self) -> int:
        return self._ids[IMAGE_TOKEN]

    @property
    def indicator_id(self) -> int:
        return self._ids[INDICATOR_TOKEN]

    def defines(self, token: str) -> bool:
        """Whether ``token`` was in the tokenizer file (not appended by this wrapper)."""
        return token not in self._appended and self._backend.token_to_id(token) is not None

    def token_to_id(self, token: str) -> int | None:
        """Id of a token string, or None."""
        return self._backend.token_to_id(token)

    def encode(self, text: str) -> list[int]:
        """Token ids of a text (no BOS/EOS is added).

        Raises:
          ValueError: ``text`` is not a str.
        """
        if not isinstance(text, str):
            raise ValueError(f"text must be a str, got {type(text).__name__}")
        return self._backend.encode(text, add_special_tokens=False).ids

    def decode(self, ids, *, skip_special_tokens: bool = False) -> str:
        """Text of token ids; ``decode(encode(x)) == x`` for the default tokenizer.

        Args:
          ids: sequence of ints (or a 1-D int array).
          skip_special_tokens: drop special tokens (padding, action...) from the text.
        Raises:
          ValueError: ids outside [0, vocab_size).
        """
        ids = [int(i) for i in np.asarray(ids).reshape(-1)]
        bad = [i for i in ids if not 0 <= i < self.vocab_size]
        if bad:
            raise ValueError(f"ids must be in [0, {self.vocab_size}), got {bad[:5]}")
        return self._backend.decode(ids, skip_special_tokens=skip_special_tokens)

    def encode_batch(
        self, texts, max_length: int, *, truncation: str = "error"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Encodes texts into a fixed-shape, right-padded batch.

        Args:
          texts: sequence of B strings.
          max_length: L, the padded length.
          truncation: what to do with a text longer than L tokens: "error" (the
            default) raises; "right" keeps its first L tokens; "left" keeps its
            last L tokens.
        Returns:
          ids: (B, L) int32, padded with ``pad_id`` after each text's tokens.
          mask: (B, L) bool, True on real tokens.
        Raises:
          ValueError: bad arguments, or (with "error") a text longer than L tokens.
        """
        if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
            raise ValueError("texts must be a sequence of str")
        if int(max_length) != max_length or max_length < 1:
            raise ValueError(f"max_length must be a positive integer, got {max_length}")
        if truncation not in TRUNCATION:
            raise ValueError(f"truncation must be one of {TRUNCATION}, got {truncation!r}")
        encoded = [e.ids for e in self._backend.encode_batch(list(texts), add_special_tokens=False)]
        too_long = [(i, len(e)) for i, e in enumerate(encoded) if len(e) > max_length]
        if too_long and truncation == "error":
            i, n = too_long[0]
            raise ValueError(
                f"texts[{i}] has {n} tokens, more than max_length={max_length} "
                f"({len(too_long)} texts too long); raise max_length or pass truncation='right'/'left'"
            )
        ids = np.full((len(encoded), int(max_length)), self.pad_id, dtype=np.int32)
        mask = np.zeros(ids.shape, dtype=bool)
        for row, e in enumerate(encoded):
            e = e[:max_length] if truncation != "left" else e[max(0, len(e) - max_length):]
            ids[row, : len(e)] = e
            mask[row, : len(e)] = True
        return ids, mask

    def save(self, path: str | os.PathLike) -> None:
        """Writes the tokenizer (special tokens included) as ``tokenizer.json``."""
        self._backend.save(os.fspath(path))
