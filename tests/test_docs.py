"""docs/model.md and the README's experiments table: navigable, self-contained, every table and figure sourced."""

import pathlib
import re
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
MODEL = ROOT / "docs" / "model.md"
README = ROOT / "README.md"
TEXT = MODEL.read_text(encoding="utf-8")
LINES = TEXT.splitlines()


def _slug(heading):
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _sections():
    """Top-level sections (## headings) other than the contents, as (heading, body)."""
    parts = re.split(r"^## (.+)$", TEXT, flags=re.M)
    return [(h, b) for h, b in zip(parts[1::2], parts[2::2]) if h != "Contents"]


def _tables():
    """(line number, caption) of every markdown table: the caption is the paragraph just above it."""
    out = []
    for i, line in enumerate(LINES):
        if line.lstrip().startswith("|") and (i == 0 or not LINES[i - 1].lstrip().startswith("|")):
            j = i - 1
            while j >= 0 and not LINES[j].strip():
                j -= 1
            para = []
            while j >= 0 and LINES[j].strip() and not LINES[j].startswith("#"):
                para.append(LINES[j])
                j -= 1
            out.append((i + 1, " ".join(reversed(para))))
    return out


@pytest.mark.parametrize("doc", [MODEL, README], ids=["model.md", "README.md"])
def test_no_reference_to_files_outside_the_repository(doc):
    text = doc.read_text(encoding="utf-8")
    for pattern in (r"DESIGN(\.md| notes)?\b", r"HARDWARE\.md", r"STYLE\.md", r"\bshared/", r"/work/"):
        hits = [ln for ln in text.splitlines() if re.search(pattern, ln)]
        assert not hits, f"{doc.name} cites something a reader cannot open ({pattern}): {hits[:3]}"


def test_no_revision_history_inline():
    for pattern in (r"\b[Ss]ession \d", r"previous version", r"re-run after", r"earlier draw", r"[Tt]hese replace",
                    r"\bwas [^.;,]{1,40}, now\b", r"\bthe (core )?issue\b"):
        hits = [ln for ln in LINES if re.search(pattern, ln)]
        assert not hits, f"revision narrative ({pattern}): {hits[:3]}"


def test_contents_lists_every_section_with_a_working_anchor():
    start = LINES.index("## Contents")
    links = []
    for line in LINES[start + 1:]:
        if line.startswith("## "):
            break
        links += re.findall(r"\[([^\]]+)\]\(#([^)]+)\)", line)
    headings = [h for h, _ in _sections()]
    assert [text for text, _ in links] == headings  # every section, in order
    assert [anchor for _, anchor in links] == [_slug(h) for h in headings]
    numbers = [re.match(r"(\d+)", h).group(1) for h in headings]
    assert numbers == sorted(numbers, key=int)  # numbering reads in order


def test_every_table_names_where_its_numbers_come_from():
    source = re.compile(r"`(python )?(experiments/\w+\.py|jaxauv/[\w/]+\.(py|json)|jaxauv \w+)[^`]*`")
    tables = _tables()
    assert len(tables) >= 12
    for line, caption in tables:
        assert source.search(caption), f"docs/model.md:{line}: the table's caption names no script or module"


def test_named_scripts_and_modules_exist():
    scripts = set(re.findall(r"experiments/(\w+\.py)", TEXT))
    assert {"closed_loop.py", "identify_logs.py", "make_figures.py"} <= scripts
    for name in scripts:
        assert (ROOT / "experiments" / name).is_file(), f"docs/model.md names experiments/{name}, which is missing"
    for path in set(re.findall(r"`(jaxauv/[\w/]+\.(?:py|json))", TEXT)):
        assert (ROOT / path).is_file(), f"docs/model.md names {path}, which is missing"
    # retired scripts are named without the experiments/ path, beside the commit that has them
    for name in ("lateral_cma.py", "hard_cma.py", "lateral_integral_search.py", "gradient_horizon.py",
                 "error_split.py"):
        assert not (ROOT / "experiments" / name).exists()
        for ln in [ln for ln in LINES if name in ln]:
            window = " ".join(LINES[max(0, LINES.index(ln) - 1):LINES.index(ln) + 2])
            assert re.search(r"commit [0-9a-f]{7,40}", window), ln


def test_cited_commits_exist():
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs git and a git checkout of the repository to look the commits up")
    for commit in set(re.findall(r"commit ([0-9a-f]{7,40})", TEXT + README.read_text(encoding="utf-8"))):
        r = subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", f"{commit}^{{commit}}"], capture_output=True)
        if r.returncode != 0 and (ROOT / ".git" / "shallow").exists():
            pytest.skip(f"shallow clone: commit {commit} is not in it")
        assert r.returncode == 0, f"cited commit {commit} is not in the history"


def test_figures_exist_are_small_and_are_generated_by_a_script():
    figures = re.findall(r"!\[[^\]]*\]\((figures/[\w.]+)\)", TEXT)
    assert figures
    generators = "".join(p.read_text(encoding="utf-8") for p in (ROOT / "experiments").glob("*.py"))
    for rel in figures:
        path = ROOT / "docs" / rel
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", rel
        assert len(data) < 150 * 1024, f"{rel} is {len(data) // 1024} KiB"
        assert path.name in generators, f"no script in experiments/ writes {path.name}"


def test_the_sections_the_readme_promises_figures_for_have_them():
    promise = re.search(r"docs/model\.md\]\(docs/model\.md\) (§\d+(?:, §\d+)*) for why and what each does, with "
                        r"figures", README.read_text(encoding="utf-8"))
    assert promise, "the README's promise of figures moved: update this test with it"
    promised = re.findall(r"§(\d+)", promise.group(1))
    assert promised == ["4", "7", "10"]
    bodies = {re.match(r"(\d+)\.", h).group(1): b for h, b in _sections() if re.match(r"\d+\.", h)}
    for number in promised:
        assert re.search(r"!\[[^\]]*\]\(figures/", bodies[number]), f"§{number} has no figure"


def test_readme_lists_every_kept_experiment():
    """Each script in experiments/ has a row in the README's table: what it reproduces, prints, and its runtime."""
    readme = README.read_text(encoding="utf-8")
    section = readme[readme.index("## Reproducing the paper"):]
    section = section[:section.index("\n## ", 1)]
    rows = {}
    for row in (ln for ln in section.splitlines() if ln.startswith("| `")):
        for name in re.findall(r"^\| `python experiments/(\w+\.py)", row):
            rows[name] = [c.strip() for c in row.strip().strip("|").split("|")]
    kept = {p.name for p in (ROOT / "experiments").glob("*.py") if not p.name.startswith("_")}
    assert kept <= set(rows), f"no row in the README's experiments table: {sorted(kept - set(rows))}"
    assert set(rows) <= kept, f"listed but missing: {sorted(set(rows) - kept)}"
    for name, cells in rows.items():
        assert len(cells) == 4 and all(cells), f"{name}: a row has command, reproduces, prints, runtime"
        assert re.search(r"\d+ s|\d+ min", cells[3]), f"{name}: no runtime in {cells[3]!r}"


def test_no_script_or_test_imports_a_retired_one():
    import ast

    retired = {"lateral_cma", "hard_cma", "lateral_integral_search", "gradient_horizon", "error_split", "_args"}
    for path in [*(ROOT / "experiments").glob("*.py"), *(ROOT / "tests").glob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] not in retired, f"{path.name} imports the retired {name}"
