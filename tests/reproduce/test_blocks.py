"""Generated table blocks in Markdown pages (dan/reproduce/blocks.py; `danctl table --write/--check`):
written between markers with one metadata line, rebuilt from the runs on the marker, and found
stale when the runs or the written figures change. Synthetic eval outputs, so each test is quick."""

from __future__ import annotations

from dan.reproduce.blocks import Block, check_file, table_text, write_block
from tests.conftest import one_error_line
from tests.eval.synthetic import pattern, write_eval

PAGE = "# Results\n\nSome prose the block must leave alone.\n\n<!-- danctl table headline -->\n\nMore prose.\n"


def _runs(root, b4_ones=(190,), b3_ones=(60,)):
    for s, ones in enumerate(b4_ones):
        write_eval(root / "runs", "B4", s, pattern(200, ones))
    for s, ones in enumerate(b3_ones):
        write_eval(root / "runs", "B3", s, pattern(200, ones))


def test_a_block_is_written_between_its_markers_and_found_stale_when_its_runs_change(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)                      # marker paths are relative to the working directory
    _runs(tmp_path)
    page = tmp_path / "results.md"
    page.write_text(PAGE)
    block = Block("headline", ("runs/*",), "headline")
    assert write_block(page, block, "danctl table 'runs/*' --layout headline") == "rewrote block headline of " \
                                                                                   f"{page}"
    text = page.read_text()
    assert text.startswith("# Results\n\nSome prose the block must leave alone.\n\n") and text.endswith("\nMore prose.\n")
    lines = text.splitlines()
    i = lines.index("<!-- danctl table headline: 'runs/*' --layout headline -->")
    assert lines[i + 1].startswith("*") and ", commit " in lines[i + 1] and "danctl table 'runs/*'" in lines[i + 1]
    assert lines[i + 3] == "| task | id | architecture | success % | training | seeds |"
    assert any(ln.startswith("| B | B4 | DAN(F+P), HF + VI | 95.0 [") for ln in lines)
    assert "<!-- /danctl table headline -->" in lines
    assert check_file(page) == []
    # the same runs on another day, commit or machine: the metadata line differs, the block is not stale
    page.write_text(text.replace(lines[i + 1], "*2000-01-01, commit 0000000, another CPU; `danctl table`*"))
    assert check_file(page) == []
    # a second seed of B4 evaluated: the block no longer says what the runs say
    write_eval(tmp_path / "runs", "B4", 1, pattern(200, 180))
    (stale,) = check_file(page)
    assert stale.name == "headline" and "95.0 [" in stale.why and "92.5 ± 3.5 (90.0–95.0)" in stale.why
    assert stale.command == f"danctl table 'runs/*' --layout headline --write {page} --block headline"
    write_block(page, block, "danctl table")          # rewritten: fresh again, the prose kept
    assert check_file(page) == [] and page.read_text().endswith("\nMore prose.\n")


def test_a_figure_edited_by_hand_is_a_stale_block(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _runs(tmp_path, b4_ones=(190, 180, 186), b3_ones=(60, 70, 64))
    page = tmp_path / "page.md"
    block = Block("all", ("runs/B3__independent__s0", "runs/B3__independent__s1", "runs/B3__independent__s2",
                          "runs/B4__e2e__s0", "runs/B4__e2e__s1", "runs/B4__e2e__s2"), contrasts=True)
    assert write_block(page, block, "danctl table") == f"wrote {page} with block all"   # a new page
    text = page.read_text()
    assert "**Each DAN against its independent twin**" in text and "| B4 | B3 | 3 / 3 | 200 |" in text
    assert check_file(page) == []
    row = next(ln for ln in text.splitlines() if ln.startswith("| B | full | bits | B4 |"))
    page.write_text(text.replace(row, row.replace("92.7 ±", "99.9 ±")))
    (stale,) = check_file(page)
    assert "99.9 ±" in stale.why and "92.7 ±" in stale.why
    assert table_text(block) in text                  # what the runs give is what was written


def test_table_write_and_check_on_the_command_line(tmp_path, monkeypatch, danctl):
    monkeypatch.chdir(tmp_path)
    _runs(tmp_path)
    page = tmp_path / "README.md"
    page.write_text(PAGE)
    code, out, err = danctl("table", "--check", page)                 # a marker never written
    assert code == 2 and "block headline is stale: it has no end marker" in one_error_line(err)
    code, out, err = danctl("table", "runs/*", "--layout", "headline", "--write", page, "--block", "headline")
    assert code == 0 and out.strip() == f"rewrote block headline of {page}", err
    assert "`danctl table 'runs/*' --layout headline --write " in page.read_text()
    code, out, err = danctl("table", "--check", page)
    assert code == 0 and "every table block matches its runs" in out, err
    write_eval(tmp_path / "runs", "B3", 0, pattern(200, 61))           # evaluated again, another figure
    code, out, err = danctl("table", "--check", page)
    line = one_error_line(err)
    assert code == 2 and "block headline is stale: its line 3 of the table reads '| B | B3 |" in line
    assert "rewrite it with `danctl table 'runs/*' --layout headline --write" in line
    for args, needle in ((["runs/*", "--write", page], "--write FILE and --block NAME go together"),
                         (["runs/*", "--write", page, "--block", "other"], "has no block other: put the line"),
                         (["runs/*", "--write", page, "--block", "a b"], "--block takes a name"),
                         (["--check", tmp_path / "runs" / "B4__e2e__s0" / "eval_test500" / "episodes.csv"],
                          "holds no `<!-- danctl table NAME: ... -->` block"),
                         ([], "give run dirs, eval dirs or summary.json files")):
        code, out, err = danctl("table", *args)
        assert code == 2 and needle in one_error_line(err), (args, err)


def test_the_readme_s_headline_is_the_table_of_the_shipped_runs(monkeypatch):
    # README.md's results table is a block over zoo/: a run added, evaluated again or a figure
    # edited by hand in the README fails here, with the command that rewrites it.
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    monkeypatch.chdir(root)
    assert "<!-- danctl table headline: 'zoo/*' --layout pairs -->" in (root / "README.md").read_text()
    assert check_file(Path("README.md")) == []


def test_the_shipped_runs_csv_is_their_table(monkeypatch, tmp_path, danctl):
    # benchmarks/results/zoo.csv is `danctl table 'zoo/*' --csv`: a zoo run added or evaluated
    # again fails here until the CSV is written again with that command.
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    monkeypatch.chdir(root)
    code, _, err = danctl("table", *sorted(str(p) for p in Path("zoo").iterdir() if p.is_dir()),
                          "--csv", str(tmp_path / "zoo.csv"))
    assert code == 0, err
    assert (tmp_path / "zoo.csv").read_text() == (root / "benchmarks" / "results" / "zoo.csv").read_text(), \
        "rewrite it: danctl table 'zoo/*' --csv benchmarks/results/zoo.csv"
