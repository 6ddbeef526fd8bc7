"""The README's main job and its Python example run as written, from the repository root, with the bundled model."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from m23d_infer.graph import DEFAULT_MODEL_PATH

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
pytestmark = pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason=f"no bundled model at {DEFAULT_MODEL_PATH}")


def _code_block(section: str, language: str) -> str:
    """The first ```language block under the README heading that starts with ``section``."""
    match = re.search(rf"^## {re.escape(section)}.*?^```{language}\n(.*?)^```", README, flags=re.MULTILINE | re.DOTALL)
    assert match, f"no {language} block under '## {section}' in README.md"
    return match.group(1)


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")  # the venv's `m23d`
    return env


def _bash(command: str) -> subprocess.CompletedProcess:
    """Run a README shell command from the repository root with the venv's tools; it must exit 0."""
    res = subprocess.run(["bash", "-c", command], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return res


def test_main_job_command_registers_the_sample():
    command = _code_block("The main job", "bash")
    assert command.startswith("m23d register ")
    outputs = [ROOT / name for name in re.findall(r"--(?:overlay|json) (\S+)", command)]
    kept = {p: p.read_bytes() for p in outputs if p.is_file()}  # a user's own file of that name survives the test
    try:
        res = _bash(command)
        result = json.loads(res.stdout)
        assert result["success"], result["reason"]
        assert all(p.is_file() and p.stat().st_size > 0 for p in outputs)
    finally:
        for p in outputs:
            if p in kept:
                p.write_bytes(kept[p])
            else:
                p.unlink(missing_ok=True)


def test_rgbd_command_registers_the_sample_with_its_depth():
    command = _code_block("RGB-D frames", "bash")
    assert command.startswith("m23d register ") and "--depth-pose" in command
    res = _bash(command)
    result = json.loads(res.stdout)
    assert result["success"] and result["pose_source"] != "image" and result["depth_fitness"] > 0


def test_color_command_registers_the_real_photo_right():
    import numpy as np

    from m23d_infer.io.readers import read_cloud
    from m23d_infer.metrics import MetricConfig, rmse

    command = _code_block("Photos and coloured clouds", "bash")
    assert command.startswith("m23d register ") and "--color-pose" in command
    res = _bash(command)
    result = json.loads(res.stdout)
    assert result["success"] and result["pose_source"] in ("color", "image+color")
    example = ROOT / "examples" / "tum-color"
    T = np.array(result["T_cam_from_cloud"])
    error = rmse(read_cloud(example / "cloud.ply"), T, np.loadtxt(example / "gt_pose.txt"))
    assert error < MetricConfig.rmse_threshold


def test_python_example_runs_with_the_bundled_model():
    code = _code_block("Python API", "python")
    assert "Registrar()" in code
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    assert "no trustworthy pose" not in res.stdout, res.stdout
    assert res.stdout.strip(), "the example printed nothing"


def test_batch_example_registers_the_manifest(tmp_path):
    block = _code_block("Pose prior", "bash")
    first = block.splitlines()[0].split("#")[0].strip()
    assert first.startswith("m23d register-batch examples/batch.csv -o results.jsonl")
    out = tmp_path / "results.jsonl"
    command = first.replace("-o results.jsonl", f"-o {out}")
    _bash(command)
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert sorted(line["id"] for line in lines) == ["sample-a", "sample-b"]
    assert all(line["error"] is None and "T_cam_from_cloud" in line for line in lines)
