#!/usr/bin/env bash
# A venv with the published openpi-client (kernels_tests/serve.rs drives `sgwam serve` with it).
# Kept outside the repository; idempotent. Prints the venv's python path on stdout.
# openpi-client 0.1.2 needs numpy < 2 and imports typing_extensions without declaring it.
set -euo pipefail
venv="${SGWAM_OPENPI_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/sgwam/openpi-venv}"
py="$venv/bin/python"
check='import importlib.metadata as m, numpy, typing_extensions, openpi_client.websocket_client_policy
assert m.version("openpi-client") == "0.1.2" and int(numpy.__version__.split(".")[0]) < 2'
if ! "$py" -c "$check" >/dev/null 2>&1; then
  python3 -m venv "$venv" >&2
  "$py" -m pip install -q --disable-pip-version-check 'openpi-client==0.1.2' 'numpy<2' typing_extensions >&2
fi
echo "$py"
