"""Precomputed text-prompt features: a frozen text encoder's outputs for a fixed set of texts
in one small file, for hosts that lack the encoder's weights.

    python -m train.prompt_features --out minilm_mt50.npz                 # every Meta-World text
    DM_PROMPT_FEATURES=minilm_mt50.npz python -m experiments.metaworld_image ...

The file (`.npz`, no pickles) holds every text's token features and pooled embedding as the
encoder computed them, and the encoder's identity record (weights / vocabulary SHA-256,
settings). Where `DM_PROMPT_FEATURES` names such a file, `build_prompt_encoder` uses it for
the text encoder it was written by (the weights need not be installed): its identity is the
recorded one, so checkpoints trained with it record, and evaluators check, the same encoder
as with the weights, and a text the file does not hold is refused by name. The all-MiniLM
weights are an 88 MB package; the 50 Meta-World task texts' features are about 1 MB.
"""

from __future__ import annotations

import json
import os

import numpy as np

from dm_jax.prompts.errors import PromptEncoderError

ENV_VAR = "DM_PROMPT_FEATURES"
FORMAT_VERSION = 1


class PrecomputedTextError(PromptEncoderError):
    pass


def export_text_features(encoder, texts, path: str) -> str:
    """Writes `encoder`'s (a dm_jax.prompts PromptEncoder's text side) features of `texts` to `path`."""
    texts = list(dict.fromkeys(texts))
    if not texts:
        raise PrecomputedTextError("no texts to export")
    entries = encoder.text.compute(texts)
    lengths = np.array([len(e["tokens"]) for e in entries], np.int32)
    tokens = np.zeros((len(texts), int(lengths.max()), encoder.text.dim), np.float32)
    for i, e in enumerate(entries):
        tokens[i, : lengths[i]] = e["tokens"]
    pooled = np.stack([np.asarray(e["pooled"], np.float32) for e in entries])
    tmp = f"{path}.tmp.npz"
    np.savez_compressed(
        tmp,
        texts=np.array(texts),
        tokens=tokens,
        lengths=lengths,
        pooled=pooled,
        identity=np.array(json.dumps(encoder.text.identity, sort_keys=True)),
        format_version=np.array(FORMAT_VERSION),
    )
    os.replace(tmp, path)
    return path


class PrecomputedText:
    """A text encoder that looks its features up in an exported file (`export_text_features`)."""

    def __init__(self, path: str):
        if not os.path.isfile(path):
            raise PrecomputedTextError(f"{ENV_VAR}={path}: no such file")
        try:
            with np.load(path, allow_pickle=False) as z:
                texts = [str(t) for t in z["texts"]]
                tokens, lengths, pooled = np.array(z["tokens"]), np.array(z["lengths"]), np.array(z["pooled"])
                self.identity = json.loads(str(z["identity"]))
                version = int(z["format_version"])
        except (OSError, KeyError, ValueError) as e:
            raise PrecomputedTextError(f"{path}: not a precomputed text-feature file ({e})") from None
        if version != FORMAT_VERSION:
            raise PrecomputedTextError(f"{path}: format version {version}, this code reads {FORMAT_VERSION}")
        n = len(texts)
        if tokens.ndim != 3 or tokens.shape[0] != n or lengths.shape != (n,) or pooled.shape[:1] != (n,):
            raise PrecomputedTextError(
                f"{path}: arrays do not match ({n} texts, tokens {list(tokens.shape)}, pooled {list(pooled.shape)})"
            )
        if not (np.isfinite(tokens).all() and np.isfinite(pooled).all()):
            raise PrecomputedTextError(f"{path}: non-finite features")
        self.path = path
        self.name = self.identity.get("name", "?")
        self.dim, self.pooled_dim = int(tokens.shape[2]), int(pooled.shape[1])
        self._rows = {t: (tokens[i, : lengths[i]], pooled[i]) for i, t in enumerate(texts)}

    def compute(self, texts):
        missing = [t for t in texts if t not in self._rows]
        if missing:
            raise PrecomputedTextError(
                f"{self.path} holds no features for the text {missing[0]!r} "
                f"({len(missing)} missing): export them with python -m train.prompt_features"
            )
        return [{"tokens": self._rows[t][0], "pooled": self._rows[t][1]} for t in texts]


def from_environment(name: str) -> PrecomputedText | None:
    """The file `DM_PROMPT_FEATURES` names, when it was written by text encoder `name`; None
    when the variable is unset. A file of another encoder is refused."""
    path = os.environ.get(ENV_VAR)
    if not path:
        return None
    text = PrecomputedText(path)
    if text.name != name:
        raise PrecomputedTextError(f"{ENV_VAR}={path} holds {text.name!r} features, the run asks for {name!r}")
    return text
