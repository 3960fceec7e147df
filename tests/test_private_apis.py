"""Third-party internals are used only where gated: the typer help hook by version, Ray's address
resolver by version with a documented fallback, and zarr's loop through its public ``sync``."""

from __future__ import annotations

import asyncio
import importlib.util

import pytest


def test_typer_help_hook_applies_on_the_tested_versions_only(monkeypatch):
    import typer

    from dan.cli import common
    assert common.plain_flags_in_help() is True            # the installed typer is a tested one
    from dan.cli.main import main
    import contextlib
    import io
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        main(["info", "--help"])
    assert "--json" in out.getvalue() and "<bool>" not in out.getvalue()
    monkeypatch.setattr(typer, "__version__", "9.0.0")
    assert common.plain_flags_in_help() is False            # an untested typer: left alone


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed (the ray extra)")
def test_ray_address_resolution_matches_without_the_private_resolver(monkeypatch):
    import ray

    from dan.datasets import ray_exec
    assert ray_exec.resolve_address("192.0.2.7:6379") == "192.0.2.7:6379"
    monkeypatch.setattr(ray, "__version__", "99.0.0")     # an untested Ray: the documented rules
    assert ray_exec.resolve_address("192.0.2.7:6379") == "192.0.2.7:6379"
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.2:6380")
    assert ray_exec.resolve_address("auto") == "10.0.0.2:6380"
    with pytest.raises(ValueError):
        ray_exec.resolve_address("nonsense")


def test_zarr_loop_is_the_loop_zarr_runs_on():
    from zarr.core.sync import sync

    from dan.datasets.writer import zarr_loop

    async def here():
        return asyncio.get_running_loop()
    loop = zarr_loop()
    assert isinstance(loop, asyncio.AbstractEventLoop) and loop is sync(here()) and loop.is_running()


def test_no_unguarded_private_imports():
    """The only private third-party names left are the gated ones above."""
    import pathlib
    import re
    root = pathlib.Path(__file__).resolve().parents[1] / "dan"
    hits = [f"{p.relative_to(root)}: {m.group(0)}" for p in root.rglob("*.py")
            for m in re.finditer(r"(ray|zarr|typer|torch|gymnasium)(\.\w+)*\._(?!_)\w+", p.read_text())]
    assert hits == ["datasets/ray_exec.py: ray._private"], hits
