"""The application must start without torch: importing the CLI loads neither torch nor training."""

import subprocess
import sys


def test_cli_import_loads_no_torch():
    code = (
        "import sys, nacmosaic.cli; "
        "bad = [m for m in ('torch', 'training', 'kornia') if m in sys.modules]; "
        "print(','.join(bad)); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, f"importing nacmosaic.cli loaded: {result.stdout.strip()} {result.stderr[-500:]}"


def test_help_runs():
    result = subprocess.run([sys.executable, "-m", "nacmosaic.cli", "--help"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "Usage" in result.stdout
