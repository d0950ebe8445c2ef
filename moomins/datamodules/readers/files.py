"""Reading JSON/YAML files and finding files, with errors that name the file and the fix."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

from moomins.errors import SceneError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


def require_dir(path: str | Path, what: str, hint: str) -> Path:
    """``path`` as a Path if it is an existing folder, else a SceneError saying ``hint``."""
    path = Path(path).expanduser()
    if not path.exists():
        raise SceneError(f"{what} {path} does not exist: {hint}")
    if not path.is_dir():
        raise SceneError(f"{what} {path} is not a folder: {hint}")
    return path


def require_file(path: Path, hint: str) -> Path:
    """``path`` if it is an existing file, else a SceneError naming it and saying ``hint``."""
    if not path.is_file():
        raise SceneError(f"missing file {path}: {hint}")
    return path


def read_json(path: Path, hint: str = "") -> Any:
    """The parsed JSON of ``path``; a missing or corrupt file raises SceneError naming it."""
    require_file(path, hint or "the folder is incomplete")
    try:
        with open(path, encoding="utf-8") as stream:
            return json.load(stream)
    except json.JSONDecodeError as error:
        raise SceneError(
            f"corrupt JSON in {path} (line {error.lineno}, column {error.colno}: {error.msg}): "
            "fix or re-create the file"
        ) from None
    except (OSError, UnicodeDecodeError) as error:
        raise SceneError(f"cannot read {path}: {error}") from None


def read_yaml(path: Path) -> Any:
    """The parsed YAML of ``path``; a corrupt file raises SceneError naming it."""
    import yaml  # only a camera.yaml needs it

    require_file(path, "the folder is incomplete")
    try:
        with open(path, encoding="utf-8") as stream:
            return yaml.safe_load(stream)
    except yaml.YAMLError as error:
        raise SceneError(f"corrupt YAML in {path} ({error}): fix or re-create the file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise SceneError(f"cannot read {path}: {error}") from None


def find_image(folder: Path, stem: str, extensions: Iterable[str] = IMAGE_EXTENSIONS) -> Path | None:
    """``folder/stem.<ext>`` for the first extension that exists (case-insensitive), or None."""
    if not folder.is_dir():
        return None
    wanted = {f"{stem}{ext}".lower() for ext in extensions}
    hits = sorted(p for p in folder.iterdir() if p.name.lower() in wanted and p.is_file())
    return hits[0] if hits else None
