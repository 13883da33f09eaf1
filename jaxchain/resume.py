"""One resume format for every long command (sweep, fit-hysteresis, fit-friction, close-loop).

A resumable command saves its progress in a JSON state file together with a *fingerprint* of what the
result depends on: the command, jaxchain's version, a hash of every input file, and the options that
change the result.  A state saved from other inputs or other options is refused with a message that
names what differs, so a stale state is never silently continued; ``restart=True`` (the CLI's
``--restart``) discards it and starts over.

Typical use::

    fp = Fingerprint.of("fit-friction", files={"dataset": folder}, options={"starts": 25, "rail": "A"})
    state = ResumeState(out / ".fit-friction_A_state.json", fp, restart=args.restart)
    if "grid" not in state:
        state["grid"] = expensive_grid_search()   # saved atomically at once
    ...
    state.finish()                                # the result is written: no state needed any more
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .io import write_json_atomic

FORMAT = "jaxchain-resume/1"


class StaleStateError(RuntimeError):
    """A saved resume state was made from other inputs, options or another jaxchain version."""


def file_digest(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file, or of a folder's files (relative names and contents, in sorted order).

    Hidden files and folders (names starting with a dot) are left out of a folder's digest: they are
    no data (DATA.md), and an output folder inside the dataset folder must not change its digest
    through its own state files.
    """
    path = Path(path)
    h = hashlib.sha256()
    files = (sorted(p for p in path.rglob("*") if p.is_file()
                    and not any(part.startswith(".") for part in p.relative_to(path).parts))
             if path.is_dir() else [path])
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else f.name).encode())
        h.update(b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        h.update(b"\0")
    return h.hexdigest()


def _canonical(value: Any) -> Any:
    """Options as JSON values (paths and other objects by their text), so they compare after a reload."""
    return json.loads(json.dumps(value, sort_keys=True, default=str))


@dataclass(frozen=True)
class Fingerprint:
    """What a command's result depends on.

    Attributes:
        command: the subcommand (``"sweep"``, ``"fit-friction"``, ...).
        version: jaxchain's version.
        files: input name → SHA-256 of the file or folder (:func:`file_digest`).
        options: option name → value (JSON), the settings that change the result.
    """

    command: str
    version: str
    files: dict[str, str] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, command: str, *, files: Mapping[str, str | os.PathLike[str] | None] | None = None,
           options: Mapping[str, Any] | None = None) -> Fingerprint:
        """Fingerprint from input paths (hashed now; ``None`` entries are recorded as absent) and options."""
        from . import __version__

        digests = {k: ("absent" if p is None else file_digest(p)) for k, p in (files or {}).items()}
        return cls(command, __version__, digests, _canonical(dict(options or {})))

    def to_json(self) -> dict[str, Any]:
        return {"command": self.command, "version": self.version, "files": self.files, "options": self.options}

    def differences(self, saved: Mapping[str, Any]) -> list[str]:
        """What differs between this fingerprint and a saved one, in words (empty: the same)."""
        diffs = []
        for key in ("command", "version"):
            if saved.get(key) != getattr(self, key):
                diffs.append(f"{key} {saved.get(key)!r} → {getattr(self, key)!r}")
        old_files, old_opts = saved.get("files", {}), saved.get("options", {})
        for name in sorted(set(old_files) | set(self.files)):
            if old_files.get(name) != self.files.get(name):
                diffs.append(f"input {name} changed" if name in old_files and name in self.files
                             else f"input {name} {'added' if name in self.files else 'removed'}")
        for name in sorted(set(old_opts) | set(self.options)):
            if old_opts.get(name, "<unset>") != self.options.get(name, "<unset>"):
                diffs.append(f"option {name} {old_opts.get(name, '<unset>')!r} → {self.options.get(name, '<unset>')!r}")
        return diffs


class ResumeState(Mapping[str, Any]):
    """The saved progress of one command, keyed by step name; every assignment is saved atomically.

    Args:
        path: the state file, or ``None`` for a run that saves nothing (the state lives in memory).
        fingerprint: what the result depends on; a saved state with another fingerprint is refused.
        restart: discard a saved state instead of resuming it.

    Raises:
        StaleStateError: the file holds the state of other inputs or options (the message says which),
            or is not a resume state at all.
    """

    def __init__(self, path: str | os.PathLike[str] | None, fingerprint: Fingerprint, *, restart: bool = False):
        self.path = None if path is None else Path(path)
        self.fingerprint = fingerprint
        self._data: dict[str, Any] = {}
        self.resumed = False
        if self.path is None or not self.path.exists():
            return
        if restart:
            self.path.unlink()
            return
        try:
            saved = json.loads(self.path.read_text(encoding="utf-8"))
            ok = isinstance(saved, dict) and saved.get("format") == FORMAT and isinstance(saved.get("data"), dict)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            ok = False
        if not ok:
            raise StaleStateError(f"{self.path} is not a jaxchain resume state ({FORMAT}); "
                                  "rerun with --restart to start over, or use another output folder")
        diffs = fingerprint.differences(saved.get("fingerprint", {}))
        if diffs:
            raise StaleStateError(f"{self.path} was saved from other inputs or settings ({'; '.join(diffs)}); "
                                  "rerun with --restart to start over, or use another output folder")
        self._data = saved["data"]
        self.resumed = True

    def __getitem__(self, key: str) -> Any:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __setitem__(self, key: str, value: Any) -> None:
        self._data[key] = _canonical(value)
        self.save()

    def update_many(self, values: Mapping[str, Any]) -> None:
        """Set several steps and save once."""
        self._data.update(_canonical(dict(values)))
        self.save()

    def save(self) -> None:
        if self.path is not None:
            write_json_atomic({"format": FORMAT, "fingerprint": self.fingerprint.to_json(), "data": self._data},
                              self.path)

    def finish(self) -> None:
        """The command's result is written: remove the state file."""
        if self.path is not None:
            self.path.unlink(missing_ok=True)
