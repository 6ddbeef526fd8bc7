import subprocess
import sys


def test_runtime_imports_without_torch():
    code = (
        "import sys, m23d_infer\n"
        "from m23d_infer import Registrar, Registration\n"
        "import m23d_infer.registrar, m23d_infer.graph, m23d_infer.overlay, m23d_infer.io.readers\n"
        "for mod in ('m23d_infer.dataset', 'm23d_infer.metrics', 'm23d_infer.evaluate'):\n"
        "    try:\n"
        "        __import__(mod)\n"
        "    except ModuleNotFoundError as exc:\n"
        "        if exc.name != mod: raise\n"
        "assert 'torch' not in sys.modules, 'the runtime imported torch'\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_metadata_only_export_commands_run_without_torch(tiny_model_path, tmp_path):
    """`m23d export MODEL.onnx --set ...` and `m23d quantize` need onnx only: they run with torch blocked."""
    code = (
        "import sys\n"
        "sys.modules['torch'] = None  # any import of torch now raises ImportError\n"
        "from typer.testing import CliRunner\n"
        "from m23d.cli.app import app\n"
        f"res = CliRunner().invoke(app, ['export', {str(tiny_model_path)!r}, '-o', {str(tmp_path / 'copy.onnx')!r},"
        " '--set', 'fine_topk=2'])\n"
        "assert res.exit_code == 0, res.output\n"
        f"res = CliRunner().invoke(app, ['quantize', {str(tiny_model_path)!r}, '-o', {str(tmp_path / 'q.onnx')!r}])\n"
        "assert res.exit_code == 0, res.output\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr + out.stdout
    assert out.stdout.strip() == "ok" and (tmp_path / "copy.onnx").is_file() and (tmp_path / "q.onnx").is_file()
