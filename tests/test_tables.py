"""The result tables a person reads: 80 columns at most, small rates in significant digits, a legend that
says what (std) is, and no last-100 columns for runs too short to have them."""

from __future__ import annotations

from dataclasses import replace

from rich.console import Console

from lamarl.cli.common import results_table
from lamarl.evaluate import ShapeResult
from lamarl.tables import rate, result_rows, results_markdown


def result(shape: str = "R", steps: int = 300, **over) -> ShapeResult:
    base = ShapeResult(
        shape=shape, m1_mean=0.5321, m1_std=0.1234, m2_mean=1163.47, m2_std=1388.21, m2_official_mean=12.34,
        m2_official_std=10.5, collisions=3, collision_steps=0.01, collisions_per_step=12.345,
        collisions_per_step_last_100=0.00043, m1_last_100=0.55, m2_last_100=104.2, collisions_entry=1,
        collisions_edge=1, collisions_interior=1, mean_reward=0.123, steps=steps, n_envs=1,
    )  # fmt: skip
    return replace(base, **over)


def test_small_rates_keep_two_significant_digits():
    assert rate(0.00043) == "0.00043" and rate(0.0004) == "0.0004" and rate(0.011) == "0.011"
    assert rate(0.0) == "0.00" and rate(0.47) == "0.47" and rate(12.154) == "12.15"


def test_terminal_table_fits_80_columns_whole():
    rows = [result(s) for s in ("R", "zigzag.png", "Avg")]
    console = Console(width=80, record=True, color_system=None)
    console.print(results_table("a long title " * 6, rows, show_reward=True))
    text = console.export_text()
    assert max(len(line) for line in text.splitlines()) <= 80
    assert "…" not in text  # no header or number cut
    assert "(1388.2)" in text and "0.00043" in text and "standard deviation" in text and "last100" in text


def test_last_100_columns_only_for_shapes_longer_than_100_steps():
    header, _ = result_rows([result(steps=20)])
    assert not any("last 100" in h for h in header)
    header, _ = result_rows([result(steps=300)])
    assert sum("last 100" in h for h in header) == 3
    assert "standard deviation" in results_markdown([result(steps=20)])
