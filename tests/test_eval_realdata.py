"""bench/eval_realdata.py without a frame: a one-line message and the FRAME_MISSING exit status that
scripts/evaluate_run.sh reads as "skip this step" (any other failure stops the script)."""

import pytest

from m23d.bench.eval_realdata import FRAME_MISSING, main


def test_a_missing_frame_exits_with_frame_missing_and_names_the_files(tmp_path, capsys):
    (tmp_path / "color.png").write_bytes(b"")  # depth.png is still missing
    with pytest.raises(SystemExit) as exit_info:
        main(["--frame", str(tmp_path)])
    assert exit_info.value.code == FRAME_MISSING != 0
    err = capsys.readouterr().err
    assert "depth.png not found" in err and "color.png" not in err and str(tmp_path) in err
