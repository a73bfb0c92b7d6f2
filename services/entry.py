"""The ``himo`` console script: the full command line, or one line saying what to install.

``pip install 'himo[client]'`` installs the light Python clients only (numpy, h5py, urllib3, grpcio):
the command line needs the library's packages (``himo[lib]``), and says so instead of a traceback.
"""

from __future__ import annotations

import sys

#: top-level packages of the ``lib`` extra (pyproject.toml) the command line imports
LIB_PACKAGES = {"scipy", "pyarrow", "matplotlib", "tqdm", "click", "dufomap", "hdbscan", "fast_hdbscan", "numba"}


def main() -> int:
    try:
        from services.cli import main as cli
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing not in LIB_PACKAGES:
            raise
        print(f"himo: the command line needs the library's packages ({missing} is not installed); "
              "this install has the Python clients only (services.client, services.grpc.client). "
              "Fix: pip install 'himo[lib]' (or 'himo[service]' for the server)", file=sys.stderr)
        return 2
    return cli()


if __name__ == "__main__":
    sys.exit(main())
