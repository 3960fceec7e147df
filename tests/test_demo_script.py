"""scripts/demo.sh's pieces: its train and eval commands work at the demo's own settings (read
from the script), on the shared toy dataset. The demo itself is checked by running it."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

DEMO = Path(__file__).resolve().parents[1] / "scripts" / "demo.sh"


def setting(name: str) -> list[str]:
    m = re.search(rf'^{name}=("[^"]*"|\S+)$', DEMO.read_text(), re.M)
    assert m, f"scripts/demo.sh has no {name}=... line"
    return shlex.split(m.group(1).strip('"'))


def test_the_demo_uses_its_settings_for_b3_b4_and_the_table():
    text = DEMO.read_text()
    assert re.search(r"train --regime independent --arch B3 .*\$TRAIN_B3", text)
    assert re.search(r"train --regime e2e --arch B4 .*\$TRAIN_B4", text)
    assert re.search(r'eval --run "\$OUT/runs/B3__independent__s0" --envs \$EVAL_ENVS', text)
    assert re.search(r'eval --run "\$OUT/runs/B4__e2e__s0" --envs \$EVAL_ENVS', text)
    assert 'table "$OUT"/runs/*' in text and "TOY SCALE" in text
    assert int(setting("EVAL_ENVS")[0]) <= 500


@pytest.mark.parametrize("exact", [pytest.param(True, marks=pytest.mark.slow), False],
                         ids=["demo-settings", "demo-flags-1-epoch"])
def test_demo_train_and_eval_commands_at_its_settings(toy_noimg_dataset, tmp_path, danctl, exact):
    """exact: the demo's settings (~40 s CPU, so slow); otherwise its flags with one epoch of one
    batch appended (the last flag wins), which checks that the commands run."""
    shorter = [] if exact else ["--max-epochs", "1", "--epoch-batches", "1"]
    runs = tmp_path / "runs"
    for arch, regime, name in (("B3", "independent", "TRAIN_B3"), ("B4", "e2e", "TRAIN_B4")):
        out = runs / f"{arch}__{regime}__s0"
        code, _, err = danctl("train", "--regime", regime, "--arch", arch, "--data", toy_noimg_dataset, "-o", out,
                              *setting(name), *shorter, "--no-progress")
        assert code == 0, err[-2000:]
        video = ["--video", "1"] if arch == "B4" else []
        code, printed, err = danctl("eval", "--run", out, "--envs", "2", *video)
        assert code == 0, err[-2000:]
        assert printed.startswith(f"wrote {out / 'eval_test500'}: 2 episodes")
    assert (runs / "B4__e2e__s0" / "eval_test500" / "videos" / "env000_ep0.webm").stat().st_size > 0
    code, printed, err = danctl("table", *sorted(runs.iterdir()))
    assert code == 0, err
    rows = [ln for ln in printed.splitlines() if ln.startswith("| B ")]
    assert len(rows) == 2 and all("6 envs × 5" in r and "test500 2 envs × 1" in r for r in rows), printed
    if not exact:
        assert all("≤ 1 epochs" in r for r in rows)
