# Create or reuse the project's virtual environment (.venv) and install everything into it.
# Sourced by scripts/demo.sh and scripts/test.sh; safe to run again (it skips work already done).
#
# torch is installed FIRST and on its own: a bare `torch` requirement on a machine without torch
# pulls a multi-GB CUDA build. MAGICIAN_TORCH selects what to install (default: the CPU build
# torch==2.13.0); pyproject.toml accepts any torch>=2.4, so an existing install is kept.
# Strict mode while it runs, then the caller's own options back: a shell that sources this file
# by hand must not start exiting on the first failing command.
_magician_caller_opts="$(set +o)"
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${MAGICIAN_VENV:-$root/.venv}"
python="${PYTHON:-python3}"

if [ ! -x "$venv/bin/python" ]; then
    echo "[env] creating virtual environment in $venv" >&2
    "$python" -m venv "$venv"
fi
export PATH="$venv/bin:$PATH"
pip() { "$venv/bin/python" -m pip --disable-pip-version-check "$@"; }

if ! "$venv/bin/python" -c "import torch" 2>/dev/null; then
    echo "[env] installing ${MAGICIAN_TORCH:-torch==2.13.0} (CPU build) before anything else" >&2
    pip install -q "${MAGICIAN_TORCH:-torch==2.13.0}"
fi

# Reinstall the project only when its dependency list changed.
stamp="$venv/.magician-installed"
want="$(sha256sum "$root/pyproject.toml" | cut -c1-16)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "[env] installing magician[dev] (editable) and its dependencies" >&2
    pip install -q -e "$root[dev]"
    echo "$want" > "$stamp"
fi
unset -f pip
eval "$_magician_caller_opts"
unset _magician_caller_opts
