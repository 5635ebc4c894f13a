"""File modes: what the process's umask grants a new file or folder (datasets, bundles)."""
from __future__ import annotations

import os


def umask() -> int:
    """The process's umask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
