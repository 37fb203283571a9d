"""qwc imported straight from a checkout (a script that puts the repository root first on sys.path, an editable install
whose finder ignores pyproject.toml's package-dir) still finds qwc.passes / qwc.arch_plugins / qwc.backends, which
live at the repository root. Runs Python with -S (no site-packages: no installed or editable qwc to fall back on)."""
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_subpackages_found_from_a_checkout(tmp_path):
    code = (f"import sys; sys.path.insert(0, {ROOT!r}); import importlib.util as u, qwc; "
            "assert qwc.__file__.startswith(sys.path[0]), qwc.__file__; "
            "print([u.find_spec('qwc.' + n).origin for n in ('passes', 'arch_plugins', 'backends')])")
    r = subprocess.run([sys.executable, "-S", "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    for n in ("passes", "arch_plugins", "backends"):
        assert os.path.join(ROOT, n, "__init__.py") in r.stdout
