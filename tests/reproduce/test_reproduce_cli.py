"""`towerwatch reproduce` end to end (reduced target seeds): files, contract keys, sanity."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from towerwatch.cli import main

METHODS = (
    "before_f_regulation",
    "after_f_regulation",
    "partial_two_point",
    "gcs_one_point",
    "partial_one_point",
    "resection_one_point",
    "resection_two_point",
)


@pytest.mark.slow
def test_reproduce_writes_report_figures_and_contract_results(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rep"
    assert main(["reproduce", "--out", str(out), "--seed", "3", "--target-seeds", "2"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["report"].endswith("report.md")
    results = json.loads((out / "results.json").read_text())
    for m in METHODS:
        row = results["table3"][m]
        assert len(row["heights_m"]) == 9
        assert set(row) >= {"me_percent", "se_m", "heights_m"}
    # the default method beats the paper's one-point column by a wide margin
    assert results["table3"]["resection_one_point"]["mean_abs_rel_error_percent"] < 6.0
    report = (out / "report.md").read_text()
    for heading in ("Table 1", "Table 2", "Table 3", "Fig. 7", "Fig. 12-13", "Targets"):
        assert heading in report
    for fig in (
        "fig7_regulation.png",
        "fig12_partial_poles.png",
        "fig13_partial_area.png",
        "fig_table3.png",
        "fig_setup.png",
    ):
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_reproduce_refuses_an_out_path_that_is_a_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["reproduce", "--out", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a directory" in err[0]
