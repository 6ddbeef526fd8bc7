"""m23d.train.generalisation: the same validation on train and val pairs, side by side."""

from m23d.train.generalisation import generalisation, main


def test_reports_both_splits_in_range(tiny_checkpoint):
    ckpt, meta = tiny_checkpoint
    data = meta.parent
    report = generalisation(ckpt, data, pairs=1)
    assert report["pairs"] == 1
    for split in ("train", "val"):
        r = report[split]
        assert r["pairs"] == 1.0 and 0.0 <= r["IR"] <= 1.0 and 0.0 <= r["FMR"] <= 1.0 and r["val_L_coarse"] > 0.0


def test_cli_prints_the_difference_and_reports_user_errors(tiny_checkpoint, tmp_path, capsys):
    ckpt, meta = tiny_checkpoint
    data = meta.parent
    assert main([str(ckpt), "--data", str(data), "--pairs", "1", "--out", str(tmp_path / "g.json")]) == 0
    out = capsys.readouterr().out
    assert "diff" in out and "val_L_coarse" in out and (tmp_path / "g.json").is_file()
    assert main([str(ckpt), "--data", str(tmp_path), "--pairs", "1"]) == 2  # no train.pkl there
    assert capsys.readouterr().err.startswith("error: no train.pkl")
