"""The documentation runs: every ```python block of README.md and docs/*.md, the strict mkdocs build, README's links.

The python blocks of one page run in order in one namespace, in a fresh temporary working directory
(one torch thread and ``MUJOCO_GL=egl``, from ``conftest.py``). A block that is not meant to run (a
fragment with names defined elsewhere) is marked by the line ``<!-- docs-test: skip -->`` right above
its fence; anything else that shows code but is not Python uses another fence language (``bash``,
``text``). Tracebacks point at the page and its line.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from torchrl.envs import EnvBase

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SKIP_MARK = "<!-- docs-test: skip -->"
FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})[ \t]*(?P<info>[^\s`]*)")


@dataclass
class CodeBlock:
    language: str
    line: int  # 1-based line of the first code line in the page
    source: str
    skipped: bool
    indent: str


def code_blocks(text: str) -> list[CodeBlock]:
    """The fenced code blocks of a Markdown page (indented fences in list items included)."""
    lines = text.splitlines()
    blocks, i = [], 0
    while i < len(lines):
        opening = FENCE.match(lines[i])
        if not opening:
            i += 1
            continue
        indent, fence = opening["indent"], opening["fence"]
        skipped = i > 0 and lines[i - 1].strip() == SKIP_MARK
        end = i + 1
        while end < len(lines) and not lines[end].strip().startswith(fence):
            end += 1
        if end == len(lines):
            raise ValueError(f"unclosed code fence opened at line {i + 1}")
        body = [line[len(indent) :] if line.startswith(indent) else line for line in lines[i + 1 : end]]
        source = textwrap.dedent("\n".join(body))
        blocks.append(CodeBlock(opening["info"].lower(), i + 2, source, skipped, indent))
        i = end + 1
    return blocks


def python_blocks(page: Path) -> list[CodeBlock]:
    return [b for b in code_blocks(page.read_text()) if b.language == "python" and not b.skipped]


def test_code_blocks_are_found_with_their_lines_and_skip_marks():
    page = "\n".join(
        [
            "# t",
            "```python",
            "a = 1",
            "```",
            "- item:",
            "",
            "   ```python",
            "   b = a + 1",
            "   ```",
            SKIP_MARK,
            "```python",
            "undefined_name",
            "```",
            "```bash",
            "ls",
            "```",
        ]
    )
    blocks = code_blocks(page)
    assert [(b.language, b.line, b.source, b.skipped, b.indent) for b in blocks] == [
        ("python", 3, "a = 1", False, ""),
        ("python", 8, "b = a + 1", False, "   "),
        ("python", 12, "undefined_name", True, ""),
        ("bash", 15, "ls", False, ""),
    ]
    with pytest.raises(ValueError, match="line 1"):
        code_blocks("```python\nx = 1\n")


RUNNABLE = [page for page in PAGES if python_blocks(page)]


@pytest.mark.parametrize("page", RUNNABLE, ids=[str(p.relative_to(ROOT)) for p in RUNNABLE])
def test_python_blocks_run(page: Path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    name = str(page.relative_to(ROOT))
    namespace = {"__name__": f"docs_{page.stem}"}
    try:
        for block in python_blocks(page):
            # Leading newlines put the block's lines at their page line numbers in tracebacks.
            code = compile("\n" * (block.line - 1) + block.source, name, "exec")
            exec(code, namespace)
    finally:
        for value in namespace.values():
            if isinstance(value, EnvBase) and not value.is_closed:
                value.close()


def test_docs_fences_start_at_the_margin():
    # mkdocs' fenced_code does not see an indented fence (in a list item): it renders as inline text.
    indented = [
        f"{page.name}:{block.line - 1}"
        for page in PAGES[1:]
        for block in code_blocks(page.read_text())
        if block.indent
    ]
    assert not indented, f"indented code fences (mkdocs renders them as text): {indented}"


def test_the_tutorial_is_tested():
    assert ROOT / "docs" / "tutorial.md" in RUNNABLE


def mkdocs_build(config: Path, site: Path) -> subprocess.CompletedProcess:
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[test]')")
    command = [
        sys.executable,
        "-m",
        "mkdocs",
        "build",
        "--strict",
        "--config-file",
        str(config),
        "--site-dir",
        str(site),
    ]
    return subprocess.run(command, cwd=config.parent, capture_output=True, text=True, timeout=120)


def test_mkdocs_build_is_strict_and_clean(tmp_path):
    result = mkdocs_build(ROOT / "mkdocs.yml", tmp_path / "site")
    assert result.returncode == 0, result.stderr[-4000:]
    assert (tmp_path / "site" / "tutorial" / "index.html").is_file()


@pytest.mark.parametrize(
    "broken, message",
    [
        ("[gone](no_such_page.md)", "no_such_page.md"),
        ("[gone](data.md#no-such-heading)", "does not contain an anchor '#no-such-heading'"),
    ],
)
def test_mkdocs_build_fails_on_a_broken_link(tmp_path, broken, message):
    shutil.copytree(ROOT / "docs", tmp_path / "docs")
    with open(tmp_path / "docs" / "index.md", "a") as page:
        page.write(f"\n{broken}\n")
    config = tmp_path / "mkdocs.yml"
    config.write_text(f"INHERIT: {ROOT / 'mkdocs.yml'}\ndocs_dir: docs\n")
    result = mkdocs_build(config, tmp_path / "site")
    assert result.returncode != 0 and message in result.stderr, result.stderr[-4000:]


MARKDOWN_LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def prose(text: str) -> str:
    """A Markdown page without its fenced code blocks."""
    return re.sub(r"```.*?```", "", text, flags=re.DOTALL)


def test_readme_relative_links_exist():
    text = prose((ROOT / "README.md").read_text())
    targets = [t for t in MARKDOWN_LINK.findall(text) if not re.match(r"^(?:[a-z]+:|#)", t)]
    assert targets, "README.md has no relative links: the pattern is broken"
    missing = [t for t in targets if not (ROOT / t.split("#")[0]).exists()]
    assert not missing, f"README.md links to missing files: {missing}"


CONFIG = ROOT / "recipes" / "config"


def leaf_keys(node, prefix: str = "") -> dict[str, object]:
    """Dotted key -> value of every leaf of a YAML mapping."""
    leaves = {}
    for key, value in node.items():
        if isinstance(value, dict):
            leaves.update(leaf_keys(value, f"{prefix}{key}."))
        else:
            leaves[f"{prefix}{key}"] = value
    return leaves


def yaml_text(value) -> str:
    """A config value as the docs' tables write it (YAML scalars, flow lists)."""
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    if isinstance(value, list):
        return "[" + ", ".join(yaml_text(v) for v in value) + "]"
    return str(value)


def markdown_table(text: str, heading: str) -> tuple[list[str], list[list[str]]]:
    """The header and body rows of the first Markdown table after ``heading``, cells stripped."""
    lines = text[text.index(heading) :].splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("|"))
    table = []
    for line in lines[first:]:
        if not line.startswith("|"):
            break
        table.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    return table[0], table[2:]


def test_config_page_documents_every_group_option_and_key():
    page = (ROOT / "docs" / "config.md").read_text()
    code_spans = set(re.findall(r"`([^`]+)`", prose(page)))
    top = yaml.safe_load((CONFIG / "config.yaml").read_text())
    top = {k: v for k, v in top.items() if k not in ("defaults", "hydra")}
    undocumented = [key for key in leaf_keys(top) if key not in code_spans]
    groups = {row[0].strip("`"): row[1] for row in markdown_table(page, "## Groups")[1]}
    for group in sorted(p.name for p in CONFIG.iterdir() if p.is_dir()):
        assert group in groups, f"docs/config.md: the group {group!r} is missing from the Groups table"
        for option in sorted(CONFIG.glob(f"{group}/*.yaml")):
            assert f"`{option.stem}`" in groups[group], f"docs/config.md: {group}={option.stem} is not listed"
            if group != "preset":  # presets: the next test, value by value
                keys = leaf_keys(yaml.safe_load(option.read_text()))
                undocumented += [f"{group}.{key}" for key in keys if key not in code_spans]
    assert not undocumented, f"docs/config.md does not document: {undocumented}"


def test_config_page_preset_table_matches_the_preset_files():
    header, rows = markdown_table((ROOT / "docs" / "config.md").read_text(), "## Presets")
    presets = [cell.strip("`") for cell in header[1:-1]]
    assert sorted(presets) == sorted(p.stem for p in (CONFIG / "preset").glob("*.yaml")), presets
    documented = {row[0].strip("`"): row[1:-1] for row in rows}
    for column, preset in enumerate(presets):
        values = leaf_keys(yaml.safe_load((CONFIG / "preset" / f"{preset}.yaml").read_text()))
        del values["name"]
        assert set(documented) == set(values), f"{preset}: keys differ: {set(documented) ^ set(values)}"
        wrong = {
            key: (documented[key][column], yaml_text(value))
            for key, value in values.items()
            if documented[key][column] != yaml_text(value)
        }
        assert not wrong, f"docs/config.md, preset {preset}: (documented, actual) {wrong}"
