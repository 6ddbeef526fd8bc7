"""m23d.train.curves draws every run's curves and refuses a folder without logs."""

import json

import numpy as np
import pytest

from m23d.train.curves import COLOURS, LEGEND_HEIGHT, draw_curves, main, run_series
from m23d_infer.errors import DataError


def _run(folder, slope, n=40):
    folder.mkdir()
    rows = [{"step": i + 1, "L_coarse": 0.9 - slope * i, "L_fine": 1.1 - slope * i} for i in range(n)]
    (folder / "train_log.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    vals = [{"step": s, "IR": 0.01 * k} for k, s in enumerate((10, 20, 30, 40))]
    (folder / "val_log.jsonl").write_text("\n".join(json.dumps(v) for v in vals) + "\n")
    return folder


def test_series_are_smoothed_and_in_percent(tmp_path):
    s = run_series(_run(tmp_path / "a", 0.001), smooth=10)
    steps, coarse = s["L_coarse"]
    assert len(steps) == len(coarse) == 31 and steps[0] == 10
    assert coarse[0] == pytest.approx(np.mean(0.9 - 0.001 * np.arange(10)))
    assert list(s["IR"][1]) == pytest.approx([0, 1, 2, 3])


def test_a_records_folder_with_the_gzipped_log_reads_the_same(tmp_path):
    import gzip

    run = _run(tmp_path / "a", 0.001)
    records = tmp_path / "records"
    records.mkdir()
    (records / "train_log.jsonl.gz").write_bytes(gzip.compress((run / "train_log.jsonl").read_bytes()))
    (records / "val_log.jsonl").write_bytes((run / "val_log.jsonl").read_bytes())
    a, b = run_series(run, smooth=10), run_series(records, smooth=10)
    assert a.keys() == b.keys() and all(np.array_equal(a[k][i], b[k][i]) for k in a for i in (0, 1))


def test_a_fine_tuned_run_continues_at_its_init_step(tmp_path):
    run = _run(tmp_path / "a", 0.001)
    (run / "train_config.json").write_text(json.dumps({"train": {}, "init_from": {"step": 12000}}))
    s = run_series(run, smooth=1)
    assert s["L_coarse"][0][0] == 12001 and list(s["IR"][0]) == [12010, 12020, 12030, 12040]
    (run / "train_config.json").write_text(json.dumps({"train": {}}))
    assert run_series(run, smooth=1)["L_coarse"][0][0] == 1


def test_picture_has_one_colour_per_run(tmp_path):
    runs = [_run(tmp_path / "a", 0.001), _run(tmp_path / "b", 0.002)]
    pic = draw_curves(runs, ["a", "b"], smooth=5, panel_size=(300, 200))
    assert pic.shape == (200 + LEGEND_HEIGHT, 900, 3) and pic.dtype == np.uint8
    for colour in COLOURS[:2]:
        assert (np.abs(pic.astype(int) - colour).sum(-1) == 0).sum() > 100
        assert (np.abs(pic[200:].astype(int) - colour).sum(-1) == 0).sum() > 20  # in the legend row
    out = tmp_path / "c.png"
    main([str(runs[0]), str(runs[1]), "-o", str(out)])
    assert out.is_file()


def test_missing_run_folder_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="train_log.jsonl"):
        run_series(tmp_path / "nope", 10)


def test_a_long_legend_wraps_onto_more_rows(tmp_path):
    runs = [_run(tmp_path / n, 0.001) for n in "abc"]
    names = [f"a rather long legend name number {k}" for k in range(3)]
    pic = draw_curves(runs, names, smooth=5, panel_size=(150, 200))  # 450 px: one name per row
    assert pic.shape == (200 + 3 * LEGEND_HEIGHT, 450, 3)
    for k, colour in enumerate(COLOURS[:3]):  # each name in its own row
        row = pic[200 + k * LEGEND_HEIGHT : 200 + (k + 1) * LEGEND_HEIGHT].astype(int)
        assert (np.abs(row - colour).sum(-1) == 0).sum() > 20
