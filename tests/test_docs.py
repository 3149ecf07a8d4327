"""Every repository-relative link in README.md and docs/ resolves to a file or directory.

Checked: markdown links and images (`[text](target)`, relative to the file that
holds them) and paths in code spans and code blocks that start with a top-level
directory of the repository (`ddvla_jax/...`, `docs/...`, `benchmarks/...`,
relative to the repository root). Web links, anchors, absolute paths and
placeholders (`checkpoints/<step>/`, `contact_sheet_{a,b}.png`, `...`) are
skipped, and so are paths a command writes (`--out=benchmarks/results/new.json`,
`OUT=benchmarks/results/dir`).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Iterable, List, Tuple

REPO = Path(__file__).resolve().parents[1]
TOP_DIRS = ("ddvla_jax", "docs", "benchmarks", "tests", "configs", "launch")

_FENCE = re.compile(r"^(```|~~~).*?^\1", re.M | re.S)
_CODE_SPAN = re.compile(r"`([^`\n]+)`")
_MD_LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_REPO_PATH = re.compile(r"(?<![\w./~$-])((?:%s)/[\w./-]*)" % "|".join(TOP_DIRS))
_PLACEHOLDER_NEXT = set("{<*[$")
# A command's output path is written by the command, not a link: `--out=benchmarks/results/x.json`.
_OUTPUT_ARG = re.compile(r"(--(out|md|output|workdir)[= ]|\bout=|>\s*)$", re.I)


def doc_files(repo: Path = REPO) -> List[Path]:
  files = [repo / "README.md", repo / "launch" / "README.md"]
  files += sorted((repo / "docs").rglob("*.md"))
  return [f for f in files if f.is_file()]


def _line(text: str, pos: int) -> int:
  return text.count("\n", 0, pos) + 1


def links(path: Path) -> Iterable[Tuple[int, str, Path]]:
  """(line, link as written, resolved path) for each repository-relative link in `path`."""
  text = path.read_text(encoding="utf-8")
  code = [(m.start(), m.group(0)) for m in _FENCE.finditer(text)]
  prose = _FENCE.sub(lambda m: " " * len(m.group(0)), text)  # keeps offsets (line numbers)
  code += [(m.start(1), m.group(1)) for m in _CODE_SPAN.finditer(prose)]
  for m in _MD_LINK.finditer(_CODE_SPAN.sub(lambda c: " " * len(c.group(0)), prose)):
    target = m.group(1)
    if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith(("#", "/")):
      continue  # web / mail link, anchor, absolute path
    target = target.split("#", 1)[0].split("?", 1)[0]
    if target:
      yield _line(text, m.start()), m.group(1), (path.parent / target).resolve()
  for start, chunk in code:
    for m in _REPO_PATH.finditer(chunk):
      ref = m.group(1).rstrip(".")
      nxt = chunk[m.end():m.end() + 1]
      if nxt in _PLACEHOLDER_NEXT or "..." in ref:
        continue  # a pattern, not a path
      if _OUTPUT_ARG.search(chunk[max(0, m.start() - 12):m.start()]):
        continue
      yield _line(text, start + m.start()), ref, (path_root(path) / ref).resolve()


def path_root(path: Path) -> Path:
  """The repository root that holds `path` (the nearest parent with a README.md and docs/)."""
  for parent in path.resolve().parents:
    if (parent / "README.md").is_file() and (parent / "docs").is_dir():
      return parent
  return REPO


def broken_links(files: Iterable[Path]) -> List[str]:
  bad = []
  for f in files:
    root = path_root(f)
    for line, ref, target in links(f):
      inside = target == root or root in target.parents
      if not inside:
        bad.append(f"{f.relative_to(root)}:{line}: {ref!r} points outside the repository")
      elif not target.exists():
        bad.append(f"{f.relative_to(root)}:{line}: {ref!r} does not exist")
  return bad


def test_doc_links_resolve():
  files = doc_files()
  assert REPO / "README.md" in files and REPO / "docs" / "design.md" in files
  bad = broken_links(files)
  assert not bad, "broken repository-relative links:\n  " + "\n  ".join(bad)


def test_checker_finds_broken_links(tmp_path):
  (tmp_path / "docs").mkdir()
  (tmp_path / "ddvla_jax").mkdir()
  (tmp_path / "ddvla_jax" / "real.py").write_text("")
  (tmp_path / "docs" / "a.md").write_text("ok\n")
  (tmp_path / "README.md").write_text(
      "see [a](docs/a.md#top), [web](https://example.com), `ddvla_jax/real.py:12`, `docs/<name>.md`\n"
      "[gone](docs/gone.md) and `ddvla_jax/missing.py`, `python -m x --out=benchmarks/results/new.json`\n"
      "`bash benchmarks/none.sh PART`, `OUT=benchmarks/results/new2 bash x.sh`\n"
      "```\ncat docs/also_gone.md\n```\n[up](../outside.md)\n")
  bad = broken_links([tmp_path / "README.md"])
  assert [b.split(": ", 1)[1] for b in bad] == [
      "'docs/gone.md' does not exist", "'../outside.md' points outside the repository",
      "'docs/also_gone.md' does not exist", "'ddvla_jax/missing.py' does not exist",
      "'benchmarks/none.sh' does not exist"], bad
  assert [b.split(":")[1] for b in bad] == ["2", "7", "5", "2", "3"], bad


def test_the_results_figure_is_built_from_the_committed_results_files(tmp_path):
  """docs/make_results_figure.py reads every recipe's results.json (a run dir that is missing
  or renamed fails here, not silently) and its numbers are the README's."""
  import importlib.util
  spec = importlib.util.spec_from_file_location("make_results_figure", REPO / "docs" / "make_results_figure.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  rows = mod.summarize()
  assert len({r["label"] for r in rows}) == len(rows) == len(mod.RECIPES)
  laptop = rows[0]["summary"]
  assert laptop["n"] == 3 and laptop["episodes"] == 500 and rows[0]["cards"] == ["CPU"]
  assert abs(laptop["mean"] - (275 + 239 + 244) / 1500) < 1e-9  # 50.5% in README.md and docs/laptop.md
  assert all(len(r["per_task"]) == 10 for r in rows)
  # DIR:EVAL reads that eval folder, not eval_spatial: the EMA and the trained params of the same three runs
  ema = next(r for r in rows if r["label"] == "mini 5k + EMA 0.999 (its EMA)")
  assert ema["rates"] == [232 / 500, 160 / 500, 303 / 500]  # 46.3% ± 11.7 in README.md and docs/laptop.md
  trained = next(r for r in rows if r["label"] == "mini 5k + EMA 0.999 (trained params)")
  assert trained["rates"] == [266 / 500, 175 / 500, 244 / 500]  # 45.7% ± 7.8
  assert abs(trained["summary"]["std"] - 0.0775342218) < 1e-9
  ten = next(r for r in rows if r["label"] == "mini 10k steps")
  assert ten["rates"] == [308 / 500, 254 / 500, 313 / 500]  # 58.3% ± 5.3 in README.md and docs/laptop.md
  # The per-task table: a row per recipe, its cells the per-task means of its runs, and the experts' 100.
  # The four suites' rows read each suite's own results (DIR:EVAL), with the README's numbers.
  suites = {r["label"]: r for r in mod.summarize(mod.SUITES)}
  assert len(suites) == len(mod.SUITES)
  for label, dirs in mod.SUITES:
    assert {r["suite"] for r in mod.load(dirs)} == {label.split(":")[0]}, label
  assert suites["long: small 3k"]["rates"] == [145 / 500]  # 29.0% in README.md
  assert abs(suites["goal: small 3k"]["summary"]["mean"] - (215 + 251) / 1000) < 1e-9  # 46.6%
  assert abs(suites["object: small 3k"]["summary"]["mean"] - (45 + 57) / 1000) < 1e-9  # 10.2%
  md = mod.per_task_table(rows).splitlines()
  assert len(md) == 2 + len(rows) + 1 and md[-1].startswith("| scripted experts |")
  cells = [c.strip() for c in md[2].strip("|").split("|")]
  assert cells[0] == rows[0]["label"] and cells[1] == "3 (CPU)" and cells[12] == "50.5 ± 3.2"
  assert [float(c.split(" ± ")[0]) for c in cells[2:12]] == [round(100 * m) for m in rows[0]["per_task"]]
  worst = min(range(10), key=lambda i: rows[0]["per_task"][i])
  assert cells[13] == f"{100 - round(100 * rows[0]['per_task'][worst])} points (task {worst})"
  out = tmp_path / "fig.png"
  mod.figure(rows, str(out))
  assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  import pytest
  with pytest.raises(FileNotFoundError, match="no spatial results for recipe run 'nope'"):
    mod.load(["nope"])
