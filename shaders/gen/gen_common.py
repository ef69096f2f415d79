"""Shared by the shader generators in this folder: write the generated shaders, or with --check
only report the ones that differ from what the generator writes."""

import pathlib
import sys

SHADERS = pathlib.Path(__file__).resolve().parent.parent


def write_or_check(script, files):
    """files: (name under shaders/, text) pairs. With --check, exits 1 if one is stale."""
    stale = False
    for name, text in files:
        path = SHADERS / name
        if "--check" in sys.argv:
            if not path.exists() or path.read_text() != text:
                print(f"{path} is stale: run python3 shaders/gen/{script}", file=sys.stderr)
                stale = True
            continue
        path.write_text(text)
        print(f"wrote {path} ({len(text.splitlines())} lines)")
    if stale:
        sys.exit(1)
