"""The iceoryx2 configuration a dejavu process uses (``dejavu_protocol::ports::iceoryx2_config``).

dejavu keeps iceoryx2's root (node and service files) in the user's private runtime folder
(``$XDG_RUNTIME_DIR/dejavu/iceoryx2/``, else ``$TMPDIR/dejavu-<uid>/iceoryx2/``, mode 0700) and
extends the shared-memory prefix with the uid and a tag of that root, whatever the iceoryx2 file
says. A client must do exactly the same to see the pipeline's services (docs/SECURITY.md).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import iceoryx2 as iox2

from .errors import ConfigError


def runtime_dir() -> Path:
    """The private runtime folder, created (0700) when missing and checked when present."""
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg is not None and os.path.isabs(xdg):
        path = Path(xdg) / "dejavu"
    else:
        path = Path(os.environ.get("TMPDIR", "/tmp")) / f"dejavu-{os.geteuid()}"
    private_dir(path)
    return path


def private_dir(path: Path) -> None:
    """Creates ``path`` (0700) or checks it is a folder (not a link) of this user, closed to others."""
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    except OSError as e:
        raise ConfigError(f"runtime folder {path}: cannot create: {e.strerror or e}") from e
    m = os.lstat(path)
    problem = None
    if stat.S_ISLNK(m.st_mode):
        problem = "is a symbolic link"
    elif not stat.S_ISDIR(m.st_mode):
        problem = "is not a folder"
    elif m.st_uid != os.geteuid():
        problem = f"is owned by uid {m.st_uid}, not by this user (uid {os.geteuid()})"
    elif m.st_mode & 0o077:
        problem = f"has mode {m.st_mode & 0o777:04o}, open to group or others (want 0700)"
    if problem:
        raise ConfigError(
            f"runtime folder {path}: {problem}; dejavu keeps its shared-memory files and locks "
            "only in a folder of its own (remove it, or set XDG_RUNTIME_DIR to a private folder)"
        )


def fnv1a(data: bytes) -> int:
    """32-bit FNV-1a: the short, stable tag of a path dejavu puts in the shared-memory prefix."""
    h = 0x811C9DC5
    for b in data:
        h = ((h ^ b) * 0x01000193) & 0xFFFFFFFF
    return h


def iceoryx2_config(path: Path) -> "iox2.config.Config":
    """Loads the iceoryx2 config file ``path`` with dejavu's root and prefix."""
    if not path.is_file():
        raise ConfigError(f"iceoryx2 config {path}: file not found")
    try:
        c = iox2.config.from_file(iox2.FilePath.new(str(path)))
    except Exception as e:  # iceoryx2 raises its own exception types
        raise ConfigError(f"iceoryx2 config {path}: {e!r}") from e
    root = runtime_dir() / "iceoryx2"
    private_dir(root)
    root_s = f"{root}/"
    g = c.global_cfg
    g.root_path = iox2.Path.new(root_s)
    prefix = f"{g.prefix.to_string()}u{os.geteuid()}_{fnv1a(root_s.encode()):08x}_"
    g.prefix = iox2.FileName.new(prefix)
    return c
