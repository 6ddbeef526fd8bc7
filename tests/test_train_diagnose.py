"""m23d.train.diagnose on a tiny checkpoint and the toy split: every diagnostic is reported and in range."""

import math

import pytest
import torch

from m23d.train.diagnose import diagnose, format_report, main


def test_diagnose_reports_every_quantity_in_range(tiny_checkpoint):
    ckpt, meta = tiny_checkpoint
    report = diagnose(ckpt, meta / "val.pkl", pairs=2, window=3, progress=False)
    m = report["mean"]
    assert report["pairs"] == 2 and len(report["per_pair"]) == 2
    for key in (
        "coarse_precision",
        "coarse_top1",
        "coarse_top1_chance",
        "fine_ir_in_oracle",
        "fine_ir_random_pick",
        "local_top1",
        "local_chance",
        "local_best_on_border",
        "local_border_chance",
        "structured_fraction",
    ):
        assert key in m and (math.isnan(m[key]) or 0.0 <= m[key] <= 1.0), key
    for key in ("cos_img_img", "cos_pcd_pcd", "cos_gt_pairs", "cos_random_pairs"):
        assert -1.0 <= m[key] <= 1.0
    assert m["window_cos_range"] >= 0.0
    assert abs(m["profile_peak_dy"]) <= 3 and abs(m["profile_peak_dx"]) <= 3
    assert 0.3 < m["local_border_chance"] < 0.7  # the ring of a 7x7 window is 24 of 49 pixels
    assert "coarse: precision" in format_report(report) and "outer ring" in format_report(report)


def test_surface_variation_tells_a_plane_from_a_corner():
    from m23d.train.diagnose import surface_variation

    g = torch.stack(torch.meshgrid(torch.arange(5.0), torch.arange(5.0), indexing="ij"), -1).reshape(-1, 2)
    plane = torch.cat([g, torch.zeros(25, 1)], 1)
    corner = torch.cat([plane, torch.stack([torch.zeros(25), g[:, 0], g[:, 1] + 1], 1)])  # two planes at 90 deg
    for pts, lo, hi in ((plane, 0.0, 1e-6), (corner, 0.05, 0.34)):
        n = len(pts)
        nbrs = torch.cat([torch.arange(n).repeat(n, 1), torch.full((n, 3), n)], 1)  # everyone, plus padding
        v = surface_variation(pts, nbrs)
        assert v.shape == (n,) and bool(((v >= lo) & (v <= hi)).all()), v


def test_diagnose_cli_finds_the_split(tiny_checkpoint, tmp_path, capsys):
    ckpt, meta = tiny_checkpoint
    assert main([str(ckpt), "--data", str(meta.parent), "--pairs", "1", "--out", str(tmp_path / "d.json")]) == 0
    assert "fine locality" in capsys.readouterr().out and (tmp_path / "d.json").is_file()
    with pytest.raises(SystemExit):
        main([str(ckpt), "--data", str(meta), "--split", "nosuch"])


def test_diagnose_cli_reports_user_errors_in_one_line(tiny_checkpoint, tmp_path, capsys):
    ckpt, meta = tiny_checkpoint
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    out = tmp_path / "d.json"
    for argv in ([str(bad), "--data", str(meta.parent)], [str(ckpt), "--data", str(meta.parent), "--pairs", "0"]):
        assert main([*argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and "Traceback" not in err and len(err.strip().splitlines()) == 1
        assert not out.exists()
