"""Run a script in a float32 process of its own: the suite runs in float64 (``conftest.py``)
and x64 is process-wide, while the product runs float32."""

import os
import subprocess
import sys

# the suite's persistent cache and executable store (conftest.py), so that a second run of the
# suite loads the process's kernels instead of compiling them
_PROLOGUE = "from jaxseq.app._cache import setup_compile_cache\nsetup_compile_cache()\n"


def run_float32(script: str, *args, timeout: float = 3000) -> str:
    """``python -c script args...`` with x64 off and the suite's compile cache; its stdout.
    Fails the test with the end of its stderr when the process fails."""
    env = {**os.environ, "JAX_ENABLE_X64": "0", "TF_CPP_MIN_LOG_LEVEL": "3"}
    proc = subprocess.run([sys.executable, "-c", _PROLOGUE + script, *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout
