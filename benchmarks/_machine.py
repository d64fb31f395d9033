"""What every benchmark prints about the machine it ran on."""
import os
import platform
import sys


def machine_info() -> dict:
    """jax version, backend, device and core counts, load average, argv.

    jax is imported here, not at module level, so that a script can set
    ``XLA_FLAGS`` before jax starts."""
    import jax

    return {"jax": jax.__version__, "backend": jax.default_backend(),
            "devices": len(jax.local_devices()), "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "argv": sys.argv[1:]}


def emit(out: dict, path: str | None) -> None:
    """Print ``out`` as one JSON line and, when ``path`` is given, write it there too."""
    import json
    from pathlib import Path

    text = json.dumps(out)
    print(text)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n")
