"""Tokenizers: a word-level one built from the training texts (tiny preset) or a local HF one.

Both come out as ``transformers.PreTrainedTokenizerFast`` with the trace's special tokens, so
they save and load with the checkpoint the same way.
"""

from __future__ import annotations

import os
from typing import Iterable

SPECIAL_TOKENS = {
    "pad_token": "[PAD]",
    "unk_token": "[UNK]",
    "bos_token": "[BOS]",
}
TRACE_TOKENS = ("[EOC]", "[IMG]", "[EOT]")
"""End of a stage without keyframe (text-only traces, a masked keyframe), a keyframe follows,
end of trace."""
MASK_TOKEN = "[MASK]"
"""Stands for a masked caption token (dynamic context masking, the trace-mask stress test)."""
ADDED_TOKENS = (*TRACE_TOKENS, MASK_TOKEN)


def build_word_tokenizer(texts: Iterable[str], min_frequency: int = 1):
    """A lower-cased word-level tokenizer over ``texts`` (instructions and captions)."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, trainers

    tok = Tokenizer(models.WordLevel(unk_token=SPECIAL_TOKENS["unk_token"]))
    tok.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Whitespace(), pre_tokenizers.Punctuation()])
    specials = list(SPECIAL_TOKENS.values()) + list(ADDED_TOKENS)
    trainer = trainers.WordLevelTrainer(special_tokens=specials, min_frequency=min_frequency)
    tok.train_from_iterator(list(texts), trainer=trainer)
    return _as_fast(tok)


def _as_fast(tok):
    """A ``tokenizers.Tokenizer`` as the checkpoints' ``PreTrainedTokenizerFast``, with IVLR's tokens."""
    from transformers import PreTrainedTokenizerFast

    fast = PreTrainedTokenizerFast(tokenizer_object=tok, **SPECIAL_TOKENS)
    fast.add_special_tokens({"additional_special_tokens": list(ADDED_TOKENS)})
    return fast


def add_words(tok, texts: Iterable[str]):
    """``(tokenizer, added)``: a word-level tokenizer that also knows the words of ``texts``
    it lacked, each given an id after every existing one (old ids unchanged, so the embedding
    rows a model learnt for them stay its own). Other tokenizers come back unchanged: a subword
    vocabulary spells any word."""
    import json

    from tokenizers import Tokenizer

    backend = json.loads(tok.backend_tokenizer.to_str())
    if backend["model"]["type"] != "WordLevel":
        return tok, []
    vocab = backend["model"]["vocab"]
    words: list[str] = []
    for text in texts:
        normalized = tok.backend_tokenizer.normalizer.normalize_str(text)
        for word, _ in tok.backend_tokenizer.pre_tokenizer.pre_tokenize_str(normalized):
            if word not in vocab and word not in words:
                words.append(word)
    if not words:
        return tok, []
    next_id = max([*vocab.values(), *(t["id"] for t in backend["added_tokens"])]) + 1
    vocab.update({w: next_id + i for i, w in enumerate(words)})
    return _as_fast(Tokenizer.from_str(json.dumps(backend))), words


def load_tokenizer(path: str | os.PathLike):
    """A tokenizer saved with the checkpoint or a local HF model directory (e.g. Qwen2.5)."""
    from transformers import AutoTokenizer

    if not os.path.isdir(path):
        raise FileNotFoundError(f"tokenizer directory {path} does not exist")
    return add_ivlr_tokens(AutoTokenizer.from_pretrained(str(path), local_files_only=True))


def add_ivlr_tokens(tok):
    """Append what IVLR needs and ``tok`` lacks (pad/unk/bos, the trace tokens, ``[MASK]``)
    after its own ids, which stay as they are."""
    add = {k: v for k, v in SPECIAL_TOKENS.items() if getattr(tok, k, None) is None}
    missing = [t for t in ADDED_TOKENS if t not in tok.get_vocab()]
    if add or missing:
        tok.add_special_tokens({**add, "additional_special_tokens": missing} if missing else add)
    return tok
