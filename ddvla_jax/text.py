"""Text tokenizers for the instruction prompt (paper Sec. "Architecture").

One interface, `TextTokenizer`, two backends:

* `HFTextTokenizer`: a Hugging Face tokenizer read from a local directory,
  which is what OpenVLA checkpoints ship (Llama-2 sentencepiece: 32000 ids,
  plus OpenVLA's added `<PAD>` = 32000; the LLM embedding is padded to 32064).
  `tokenizer.json` is read with the `tokenizers` library; a directory with only
  a slow tokenizer (`tokenizer.model`) goes through transformers' AutoTokenizer.
  Both use local files only: nothing is ever downloaded.
* `BuiltinTextTokenizer`: a word-level tokenizer for training from scratch,
  built from the training instructions and saved (JSON) with the checkpoint.
  Text is lower-cased and split into words (letters/digits, with inner `'`
  and `-`) and single punctuation characters. Special ids: pad 0, bos 1,
  eos 2, unk 3. Words not seen at build time (out of distribution) map to
  unk, so `decode(encode(t))` shows them as `<unk>`; in-vocabulary text
  round-trips to its normalized form (`BuiltinTextTokenizer.normalize`).

`encode()` never adds BOS: the VLA prepends `VLAConfig.bos_id` itself, so it
must equal the tokenizer's BOS (`check_vocab`). `load_text_tokenizer(dir)`
picks the backend from the saved files: `text_tokenizer.json` (builtin) first,
else HF files.

Prompts follow OpenVLA: `OPENVLA_PROMPT.format(instruction=instr.lower())`.
`encode_prompts` right-pads to `max_len` (`valid` marks real tokens) and
truncates longer prompts from the right (keeps the first `max_len` ids) with a
one-time warning, or raises with `on_overflow="error"`.

Note for OpenVLA-initialized models: OpenVLA trained on "...\nOut: " + actions,
so with Llama-2 its last prompt token is the empty piece 29871 ('▁'), which its
`predict_action` appends at inference. `OPENVLA_PROMPT + " "` should reproduce that with the HF Llama-2
tokenizer.json (not checked here: the tests have no real tokenizer).
"""
from __future__ import annotations

import abc
import collections
import json
import os
import re
import warnings
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

OPENVLA_PROMPT = "In: What action should the robot take to {instruction}?\nOut:"

BUILTIN_FILE = "text_tokenizer.json"
HF_FILES = ("tokenizer.json", "tokenizer_config.json", "tokenizer.model")
_HF_SIDE_FILES = ("tokenizer_config.json", "special_tokens_map.json", "added_tokens.json")


class TextTokenizer(abc.ABC):
  """Instruction text <-> token ids. Ids lie in [0, vocab_size)."""

  kind: str = ""

  @abc.abstractmethod
  def encode(self, text: str) -> List[int]:
    """text -> ids, without BOS/EOS (the VLA prepends BOS)."""

  @abc.abstractmethod
  def decode(self, ids: Iterable[int]) -> str:
    """ids -> text (special tokens skipped)."""

  @property
  @abc.abstractmethod
  def vocab_size(self) -> int:
    """Number of ids the tokenizer can emit (added tokens included)."""

  @property
  @abc.abstractmethod
  def pad_id(self) -> int:
    """Id written into padded prompt slots (masked out by `valid`)."""

  @property
  @abc.abstractmethod
  def bos_id(self) -> Optional[int]:
    """BOS id (None if the tokenizer has none)."""

  @abc.abstractmethod
  def save(self, directory: str) -> None:
    """Write the files `load_text_tokenizer(directory)` reads back."""


# ----------------------------------------------------------------------------- builtin

_WORD_RE = re.compile(r"[a-z0-9]+(?:['\-][a-z0-9]+)*|[^\sa-z0-9]")
_ATTACH_LEFT = set(".,;:!?%)]}")
_ATTACH_RIGHT = set("([{")


class BuiltinTextTokenizer(TextTokenizer):
  """Word-level tokenizer built from the training instructions (see module docstring)."""

  kind = "builtin_word"
  SPECIALS = ("<pad>", "<bos>", "<eos>", "<unk>")
  PAD, BOS, EOS, UNK = 0, 1, 2, 3

  def __init__(self, tokens: Sequence[str]):
    tokens = list(tokens)
    if tuple(tokens[:4]) != self.SPECIALS:
      raise ValueError(f"BuiltinTextTokenizer: the first tokens must be {self.SPECIALS}; got {tokens[:4]}")
    if len(set(tokens)) != len(tokens):
      dup = [t for t, n in collections.Counter(tokens).items() if n > 1]
      raise ValueError(f"BuiltinTextTokenizer: duplicate tokens {dup[:10]}")
    self._itos = tokens
    self._stoi = {t: i for i, t in enumerate(tokens)}

  @staticmethod
  def split(text: str) -> List[str]:
    """Lower-cases and splits into words and punctuation characters."""
    if not isinstance(text, str):
      raise TypeError(f"text must be str; got {type(text).__name__}")
    return _WORD_RE.findall(text.lower())

  @classmethod
  def normalize(cls, text: str) -> str:
    """The form in which in-vocabulary text round-trips through encode/decode."""
    return cls._join(cls.split(text))

  @staticmethod
  def _join(words: Sequence[str]) -> str:
    out = ""
    for w in words:
      if out and w not in _ATTACH_LEFT and out[-1] not in _ATTACH_RIGHT:
        out += " "
      out += w
    return out

  @classmethod
  def build(cls, instructions: Sequence[str], min_count: int = 1,
            max_vocab: Optional[int] = None) -> "BuiltinTextTokenizer":
    """Vocabulary of the words in `instructions` (templates included if the caller
    passes formatted prompts: `build_for_prompts`).

    Words are ordered by count (desc), then alphabetically, so the same
    instructions always give the same ids. min_count: drop rarer words (-> unk).
    max_vocab: cap on the total size (specials included).
    """
    if isinstance(instructions, str):
      raise TypeError("instructions must be a list of str, not one str")
    counts = collections.Counter(w for text in instructions for w in cls.split(text))
    words = sorted((w for w, n in counts.items() if n >= min_count), key=lambda w: (-counts[w], w))
    if max_vocab is not None:
      if max_vocab < len(cls.SPECIALS):
        raise ValueError(f"max_vocab must be >= {len(cls.SPECIALS)}; got {max_vocab}")
      words = words[:max_vocab - len(cls.SPECIALS)]
    return cls(list(cls.SPECIALS) + words)

  @classmethod
  def build_for_prompts(cls, instructions: Sequence[str], template: str = OPENVLA_PROMPT,
                        **kw) -> "BuiltinTextTokenizer":
    """`build` over the formatted prompts, so the template's words are in the vocabulary."""
    return cls.build([format_prompt(i, template) for i in instructions], **kw)

  def encode(self, text: str) -> List[int]:
    return [self._stoi.get(w, self.UNK) for w in self.split(text)]

  def decode(self, ids: Iterable[int]) -> str:
    words = []
    for i in ids:
      i = int(i)
      if not 0 <= i < len(self._itos):
        raise ValueError(f"decode: id {i} is outside the vocabulary [0, {len(self._itos)})")
      if i in (self.PAD, self.BOS, self.EOS):
        continue
      words.append(self._itos[i])
    return self._join(words)

  @property
  def vocab_size(self) -> int:
    return len(self._itos)

  @property
  def pad_id(self) -> int:
    return self.PAD

  @property
  def bos_id(self) -> int:
    return self.BOS

  @property
  def eos_id(self) -> int:
    return self.EOS

  @property
  def unk_id(self) -> int:
    return self.UNK

  @property
  def tokens(self) -> List[str]:
    return list(self._itos)

  def save(self, directory: str) -> None:
    os.makedirs(directory, exist_ok=True)
    with open(os.path.join(directory, BUILTIN_FILE), "w") as f:
      json.dump({"kind": self.kind, "version": 1, "tokens": self._itos}, f, indent=0)

  @classmethod
  def load(cls, directory: str) -> "BuiltinTextTokenizer":
    path = os.path.join(directory, BUILTIN_FILE)
    with open(path) as f:
      d = json.load(f)
    if d.get("kind") != cls.kind or "tokens" not in d:
      raise ValueError(f"{path}: not a builtin text tokenizer (kind={d.get('kind')!r}, "
                       f"expected {cls.kind!r} with a 'tokens' list)")
    return cls(d["tokens"])

  def __repr__(self) -> str:
    return f"BuiltinTextTokenizer(vocab_size={self.vocab_size})"


# ----------------------------------------------------------------------------- Hugging Face

def _token_str(v) -> Optional[str]:
  """tokenizer_config values are a str or an AddedToken dict ({'content': ...})."""
  if isinstance(v, dict):
    return v.get("content")
  return v if isinstance(v, str) else None


class HFTextTokenizer(TextTokenizer):
  """A Hugging Face tokenizer from a local directory (see module docstring)."""

  kind = "hf"

  def __init__(self, tokenizer, backend: str, side_files: Optional[Dict[str, dict]] = None):
    self._tok = tokenizer
    self.backend = backend               # 'tokenizers' | 'transformers'
    self._side = dict(side_files or {})  # tokenizer_config.json etc. (tokenizers backend)
    self._bos, self._eos, self._pad = self._special_ids()

  @classmethod
  def from_directory(cls, path: str, backend: str = "auto") -> "HFTextTokenizer":
    """Load from `path` (local files only).

    backend: 'auto' (tokenizer.json via `tokenizers` if present, else transformers),
      'tokenizers' or 'transformers'.
    """
    if backend not in ("auto", "tokenizers", "transformers"):
      raise ValueError(f"backend={backend!r}; expected 'auto', 'tokenizers' or 'transformers'")
    if not os.path.isdir(path):
      raise FileNotFoundError(f"HFTextTokenizer: {path!r} is not a directory")
    present = [f for f in HF_FILES if os.path.isfile(os.path.join(path, f))]
    if not present:
      raise FileNotFoundError(
          f"HFTextTokenizer: {path!r} holds none of {list(HF_FILES)}; found "
          f"{sorted(os.listdir(path))[:20]}")
    has_json = "tokenizer.json" in present
    if backend == "tokenizers" or (backend == "auto" and has_json):
      if not has_json:
        raise FileNotFoundError(f"HFTextTokenizer: backend='tokenizers' needs {path}/tokenizer.json")
      import tokenizers
      tok = tokenizers.Tokenizer.from_file(os.path.join(path, "tokenizer.json"))
      side = {}
      for name in _HF_SIDE_FILES:
        p = os.path.join(path, name)
        if os.path.isfile(p):
          with open(p) as f:
            side[name] = json.load(f)
      return cls(tok, "tokenizers", side)
    from transformers import AutoTokenizer
    try:
      tok = AutoTokenizer.from_pretrained(path, local_files_only=True)
    except Exception as e:  # transformers raises many types here
      raise FileNotFoundError(f"HFTextTokenizer: transformers could not load a tokenizer from "
                              f"{path!r} (files: {present}): {e}") from e
    return cls(tok, "transformers")

  # -------------------------------------------------------------- specials
  def _special_ids(self) -> Tuple[Optional[int], Optional[int], Optional[int]]:
    if self.backend == "transformers":
      t = self._tok
      return t.bos_token_id, t.eos_token_id, t.pad_token_id
    cfg = dict(self._side.get("special_tokens_map.json", {}))
    cfg.update({k: v for k, v in self._side.get("tokenizer_config.json", {}).items()
                if k in ("bos_token", "eos_token", "pad_token") and v is not None})
    ids = []
    for key in ("bos_token", "eos_token", "pad_token"):
      s = _token_str(cfg.get(key))
      i = None if s is None else self._tok.token_to_id(s)
      if s is not None and i is None:
        raise ValueError(f"HFTextTokenizer: {key}={s!r} from tokenizer_config.json is not in the vocabulary")
      ids.append(i)
    return tuple(ids)

  # ------------------------------------------------------------- interface
  def encode(self, text: str) -> List[int]:
    if not isinstance(text, str):
      raise TypeError(f"text must be str; got {type(text).__name__}")
    if self.backend == "transformers":
      return list(self._tok.encode(text, add_special_tokens=False))
    return list(self._tok.encode(text, add_special_tokens=False).ids)

  def decode(self, ids: Iterable[int]) -> str:
    ids = [int(i) for i in ids]
    return self._tok.decode(ids, skip_special_tokens=True)

  @property
  def vocab_size(self) -> int:
    if self.backend == "transformers":
      return len(self._tok)
    return self._tok.get_vocab_size(with_added_tokens=True)

  @property
  def base_vocab_size(self) -> int:
    """Vocabulary without added tokens (OpenVLA's action ids count down from it)."""
    if self.backend == "transformers":
      return int(self._tok.vocab_size)
    return self._tok.get_vocab_size(with_added_tokens=False)

  @property
  def pad_id(self) -> int:
    """The pad token if defined, else EOS, else 0 (padding is masked out anyway)."""
    for i in (self._pad, self._eos):
      if i is not None:
        return int(i)
    return 0

  @property
  def bos_id(self) -> Optional[int]:
    return None if self._bos is None else int(self._bos)

  @property
  def eos_id(self) -> Optional[int]:
    return None if self._eos is None else int(self._eos)

  def save(self, directory: str) -> None:
    os.makedirs(directory, exist_ok=True)
    if self.backend == "transformers":
      self._tok.save_pretrained(directory)
      return
    self._tok.save(os.path.join(directory, "tokenizer.json"))
    for name, d in self._side.items():
      with open(os.path.join(directory, name), "w") as f:
        json.dump(d, f, indent=2)

  def __repr__(self) -> str:
    return f"HFTextTokenizer(backend={self.backend!r}, vocab_size={self.vocab_size}, bos={self.bos_id})"


# ----------------------------------------------------------------------------- loading

def load_text_tokenizer(directory: str) -> TextTokenizer:
  """Load whatever `TextTokenizer.save(directory)` wrote (builtin first, else HF files)."""
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"load_text_tokenizer: {directory!r} is not a directory")
  if os.path.isfile(os.path.join(directory, BUILTIN_FILE)):
    return BuiltinTextTokenizer.load(directory)
  if any(os.path.isfile(os.path.join(directory, f)) for f in HF_FILES):
    return HFTextTokenizer.from_directory(directory)
  raise FileNotFoundError(
      f"load_text_tokenizer: {directory!r} has neither {BUILTIN_FILE} (builtin) nor any of "
      f"{list(HF_FILES)} (Hugging Face); found {sorted(os.listdir(directory))[:20]}")


# ----------------------------------------------------------------------------- prompts

def format_prompt(instruction: str, template: str = OPENVLA_PROMPT, lowercase: bool = True) -> str:
  """OpenVLA-style prompt; the instruction is lower-cased as OpenVLA does (lowercase=True)."""
  if "{instruction}" not in template:
    raise ValueError(f"template must contain '{{instruction}}'; got {template!r}")
  if not isinstance(instruction, str):
    raise TypeError(f"instruction must be str; got {type(instruction).__name__}")
  instruction = instruction.strip()
  return template.format(instruction=instruction.lower() if lowercase else instruction)


_warned_truncation = False


def longest_prompt(tokenizer: TextTokenizer, instructions: Sequence[str], template: str = OPENVLA_PROMPT,
                   lowercase: bool = True) -> int:
  """Ids in the longest formatted prompt of `instructions` (no BOS)."""
  return max((len(tokenizer.encode(format_prompt(i, template, lowercase))) for i in instructions), default=0)


def encode_prompts(tokenizer: TextTokenizer, instructions: Sequence[str], max_len: int,
                   template: str = OPENVLA_PROMPT, lowercase: bool = True,
                   on_overflow: str = "warn") -> Tuple[np.ndarray, np.ndarray]:
  """Formats and encodes a batch of instructions.

  Returns (ids [B, max_len] int32 right-padded with `tokenizer.pad_id`,
  valid [B, max_len] bool). No BOS (the VLA prepends it).
  on_overflow: a prompt longer than max_len is truncated to its first max_len
    ids with one warning per process ('warn'), or raises ValueError ('error').
  """
  global _warned_truncation
  if isinstance(instructions, str):
    raise TypeError("instructions must be a list of str, not one str")
  if on_overflow not in ("warn", "error"):
    raise ValueError(f"on_overflow={on_overflow!r}; expected 'warn' or 'error'")
  if max_len < 1:
    raise ValueError(f"max_len must be >= 1; got {max_len}")
  b = len(instructions)
  ids = np.full((b, max_len), tokenizer.pad_id, np.int32)
  valid = np.zeros((b, max_len), bool)
  for i, instr in enumerate(instructions):
    toks = tokenizer.encode(format_prompt(instr, template, lowercase))
    if len(toks) > max_len:
      msg = (f"prompt {i} has {len(toks)} tokens > max_len={max_len} (instruction {instr!r}); "
             f"truncated to the first {max_len}. Raise VLAConfig.max_prompt_len to keep it all.")
      if on_overflow == "error":
        raise ValueError(msg)
      if not _warned_truncation:
        warnings.warn(msg + " (warned once)", stacklevel=2)
        _warned_truncation = True
      toks = toks[:max_len]
    ids[i, :len(toks)] = toks
    valid[i, :len(toks)] = True
  return ids, valid


def check_vocab(tokenizer: TextTokenizer, vla_config) -> None:
  """Raise ValueError if `tokenizer` does not fit `vla_config` (a VLAConfig).

  The LLM embedding needs a row for every id (llm.vocab_size >= tokenizer.vocab_size;
  OpenVLA: 32001 ids in a 32064-row table), and the BOS the VLA prepends
  (`vla_config.bos_id`) must be the tokenizer's.
  """
  v_model, v_tok = int(vla_config.llm.vocab_size), int(tokenizer.vocab_size)
  if v_model < v_tok:
    raise ValueError(
        f"text tokenizer {tokenizer!r} emits ids up to {v_tok - 1} but the LLM embedding has only "
        f"llm.vocab_size={v_model} rows; use llm.vocab_size >= {v_tok} (OpenVLA pads 32001 -> 32064)")
  bos = tokenizer.bos_id
  if bos is not None and int(bos) != int(vla_config.bos_id):
    raise ValueError(f"VLAConfig.bos_id={vla_config.bos_id} but the text tokenizer's BOS id is {bos}; "
                     f"set bos_id={bos} in the VLAConfig")
