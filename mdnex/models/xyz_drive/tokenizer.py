"""Goal prompts and the tokenisers that turn them (and explanations) into token ids.

The goal prompt follows the paper: ``<goal> east=Xm, north=Ym, yaw=Z° </goal>`` with the
next waypoint's ENU offset from the ego [m] and its heading relative to the ego [deg].
With real Llama-3 weights the Llama-3 tokenizer is used; otherwise a small word-level
vocabulary shipped beside this module (``vocab.txt``), where numbers are split into digits.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

VOCAB_FILE = Path(__file__).resolve().parent / "vocab.txt"
SPECIALS = ("<pad>", "<bos>", "<eos>", "<unk>")
PAD, BOS, EOS, UNK = range(4)
_WORD = re.compile(r"<\/?goal>|[a-z]+|[0-9]|[^\sa-z0-9]")


def goal_prompt(east_m: float, north_m: float, rel_yaw_rad: float) -> str:
    """The paper's waypoint prompt, values rounded to 0.1 m and 1 degree."""
    return (f"<goal> east={east_m:.1f}m, north={north_m:.1f}m, "
            f"yaw={int(round(np.degrees(rel_yaw_rad)))}\u00b0 </goal>")


class WordTokenizer:
    """Word-level tokeniser over a fixed vocabulary (lower-cased words, single digits, punctuation)."""

    def __init__(self, vocab: list[str] | tuple[str, ...]):
        vocab = list(vocab)
        if tuple(vocab[:4]) != SPECIALS:
            raise ValueError(f"vocabulary must start with {SPECIALS}")
        if len(set(vocab)) != len(vocab):
            raise ValueError("vocabulary has duplicate entries")
        self.vocab = vocab
        self.index = {w: i for i, w in enumerate(vocab)}
        self.pad_id, self.bos_id, self.eos_id, self.unk_id = PAD, BOS, EOS, UNK

    @classmethod
    def bundled(cls) -> WordTokenizer:
        words = [w.strip() for w in VOCAB_FILE.read_text(encoding="utf-8").splitlines()]
        return cls([w for w in words if w and not w.startswith("#")])

    def __len__(self) -> int:
        return len(self.vocab)

    def tokenize(self, text: str) -> list[str]:
        return _WORD.findall(text.lower())

    def encode(self, text: str) -> list[int]:
        return [self.index.get(t, UNK) for t in self.tokenize(text)]

    def decode(self, ids) -> str:
        words = []
        for i in ids:
            i = int(i)
            if i == EOS:
                break
            if i in (PAD, BOS) or i >= len(self.vocab):
                continue
            words.append(self.vocab[i])
        text = " ".join(words)
        # glue punctuation and digit runs back together for readability
        text = re.sub(r" ([,.;:!?%\u00b0])", r"\1", text)
        text = re.sub(r"(?<=\d) (?=[\d.])|(?<=\d\.) (?=\d)", "", text)
        return text


class HFTokenizer:
    """Adapter over a local Hugging Face tokenizer (the Llama-3 one shipped with real weights)."""

    def __init__(self, path: str):
        from transformers import AutoTokenizer

        self.tok = AutoTokenizer.from_pretrained(path, local_files_only=True)
        self.pad_id = self.tok.pad_token_id if self.tok.pad_token_id is not None else self.tok.eos_token_id
        self.bos_id = self.tok.bos_token_id
        self.eos_id = self.tok.eos_token_id
        self.unk_id = self.tok.unk_token_id if self.tok.unk_token_id is not None else self.eos_id

    def __len__(self) -> int:
        return len(self.tok)

    def encode(self, text: str) -> list[int]:
        return self.tok.encode(text, add_special_tokens=False)

    def decode(self, ids) -> str:
        ids = list(map(int, ids))
        if self.eos_id in ids:
            ids = ids[:ids.index(self.eos_id)]
        return self.tok.decode(ids, skip_special_tokens=True).strip()


def encode_batch(tok, texts: list[str], max_len: int, add_eos: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Right-padded ids (B, max_len) int64 and a bool mask; long texts are cut at max_len."""
    ids = np.full((len(texts), max_len), tok.pad_id, dtype=np.int64)
    mask = np.zeros((len(texts), max_len), dtype=bool)
    for b, t in enumerate(texts):
        seq = tok.encode(t) + ([tok.eos_id] if add_eos else [])
        seq = seq[:max_len]
        ids[b, :len(seq)] = seq
        mask[b, :len(seq)] = True
    return ids, mask


def load_tokenizer(spec: str, vocab: list[str] | None = None):
    """``bundled`` (or an explicit vocabulary from a checkpoint) or a local tokenizer folder."""
    if spec == "bundled":
        return WordTokenizer(vocab) if vocab else WordTokenizer.bundled()
    return HFTokenizer(spec)
