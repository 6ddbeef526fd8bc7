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
