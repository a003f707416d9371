"""Reading and writing the files stages exchange, checked against their contracts (`pipeline.io.contracts`).

Writes are atomic (a temporary file in the same directory, then rename): an interrupted run never
leaves a half-written file that a later stage would read. Reads check what they read: a table's
columns and types, a document's keys and types; malformed content is one `InputFileError` line
naming the file and the key.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import ValidationError

from pipeline.errors import InputFileError, OutputError
from pipeline.io.contracts import Document

D = TypeVar("D", bound=Document)

#: documents are small; anything bigger is not one of ours (and would be read into memory)
MAX_DOCUMENT_BYTES = 256 * 1024 * 1024


def atomic_write(path: Path, write: Callable[[str], Any]) -> None:
    """Call ``write(tmp_path)`` on a temporary file beside `path`, then rename it into place."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale(path.parent, f".{path.name}.")
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600; outputs are ordinary files
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def pid_alive(pid: int) -> bool:
    """Whether a process of that id exists (ours or another user's)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale(directory: Path, prefix: str) -> None:
    """Remove ``<prefix><pid>.*`` entries of `directory` that we own and whose process is gone: the
    temporaries of a run that was killed (SIGKILL leaves no chance to clean up)."""
    try:
        entries = list(Path(directory).iterdir())
    except OSError:
        return
    for p in entries:
        rest = p.name[len(prefix):] if p.name.startswith(prefix) else ""
        pid = rest.split(".", 1)[0].split("-", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid() or pid_alive(int(pid)):
            continue
        try:
            if p.lstat().st_uid != os.getuid():
                continue
        except OSError:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


@contextmanager
def work_directory(prefix: str) -> Iterator[Path]:
    """A temporary directory ``<tmp>/<prefix><pid>.XXXX`` removed at the end; those left by runs
    that were killed (SIGKILL) are removed by the next run."""
    base = Path(tempfile.gettempdir())
    remove_stale(base, prefix)
    tmp = Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}.", dir=base))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where the system
    cannot (then the caller renames twice)."""
    import ctypes
    import errno

    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _carry(src: Path, dst: Path) -> None:
    """`src` (a file or a directory tree) at `dst` as hard links (a copy where links cannot be made):
    the files of a set are only ever replaced by rename, never changed in place, so sharing them is safe."""
    if src.is_dir() and not src.is_symlink():
        dst.mkdir()
        for child in src.iterdir():
            _carry(child, dst / child.name)
        return
    try:
        os.link(src, dst, follow_symlinks=False)
    except OSError:
        shutil.copy2(src, dst, follow_symlinks=False)


@contextmanager
def replaced_directory(target: Path, *, update: Iterable[str] | None = None) -> Iterator[Path]:
    """A fresh temporary directory beside `target`; on success it replaces `target` as a whole
    (the old set of files or the new one, never a mix, even if the process is killed: the two are
    exchanged in one step where the system can, and a run killed between two renames is repaired
    by the next), on failure it is removed. Temporaries of killed runs are removed by the next.

    With `update` (names), the new set starts as the old one without those entries (carried over as
    hard links), and the caller writes the entries it replaces: a stage that adds its files to
    another stage's directory (select into fit's) changes it in one step too."""
    target = Path(target)
    prefix = f".{target.name}."
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        old_dirs = sorted(target.parent.glob(f"{glob_escape(prefix)}old-*"))
        for old in old_dirs:
            pid = old.name.rsplit("-", 1)[-1]
            if not pid.isdigit() or pid_alive(int(pid)):
                continue
            if not target.exists():  # killed between the two renames: the old set comes back
                os.replace(old, target)
            else:  # killed before it removed the old set
                shutil.rmtree(old, ignore_errors=True)
        remove_stale(target.parent, prefix)
        tmp = Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}.", suffix=".tmp", dir=target.parent))
    except OSError as exc:
        raise OutputError(f"cannot write {target}: {exc.strerror or exc}") from None
    try:
        if update is not None and target.is_dir():
            replaced = set(update)
            for entry in sorted(target.iterdir()):
                if entry.name not in replaced and not entry.name.startswith("."):
                    _carry(entry, tmp / entry.name)
        try:
            yield tmp
        except OutputError as exc:  # name the files as the user knows them, not by the temporary directory
            raise OutputError(str(exc).replace(str(tmp), str(target))) from None
        tmp.chmod(0o755)
        if target.exists() and target.is_dir() and _exchange(tmp, target):
            shutil.rmtree(tmp, ignore_errors=True)  # now the old set
        else:
            moved: Path | None = None
            if target.exists():
                moved = target.parent / f"{prefix}old-{os.getpid()}"
                os.replace(target, moved)
            os.replace(tmp, target)
            if moved is not None:
                shutil.rmtree(moved, ignore_errors=True)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise OutputError(f"cannot write {target}: {exc.strerror or exc}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def glob_escape(text: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in text)


def write_table(path: Path, table: pa.Table, schema: pa.Schema) -> None:
    if not table.schema.equals(schema):
        raise AssertionError(f"table for {path.name} does not match its schema:\n{table.schema}\nvs\n{schema}")
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def write_json(path: Path, data: Any) -> None:
    write_text(path, json.dumps(data, indent=1, sort_keys=False) + "\n")


def write_document(path: Path, doc: Document) -> None:
    """A document as indented JSON (checked against its contract when it was made)."""
    write_text(path, doc.model_dump_json(indent=1) + "\n")


def safe_file_name(name: str, suffix: str = "") -> str:
    """A file name made from a name that comes from a spec, a log or a schema: letters, digits,
    ``_``, ``-`` and inner dots kept, anything else (separators, ``..``, a leading dot) replaced, and
    a short hash of the name added when it had to change, so that two names never share a file. The
    result never leaves the directory it is joined to."""
    import re

    clean = re.sub(r"[^A-Za-z0-9_.-]", "_", name).strip(".")[:100] or "unnamed"
    if clean != name:
        clean = f"{clean}-{hashlib.sha256(name.encode('utf-8', 'surrogatepass')).hexdigest()[:8]}"
    return clean + suffix


def regular_file(path: Path, what: str = "file") -> Path:
    """`path` if it is a regular file; else a one-line error (FIFOs and devices never end)."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise InputFileError(f"{path}: no such {what}") from None
    except OSError as exc:
        raise InputFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(mode):
        raise InputFileError(f"{path} is a directory, expected a {what}")
    if not stat.S_ISREG(mode):
        raise InputFileError(f"{path} is not a regular file (a pipe or a device?); expected a {what}")
    return Path(path)


def read_bytes(path: Path, *, limit: int = MAX_DOCUMENT_BYTES, what: str = "file") -> bytes:
    regular_file(path, what)
    try:
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except OSError as exc:
        raise InputFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    if len(data) > limit:
        raise InputFileError(f"{path} is larger than {limit >> 20} MB: not a {what} of this pipeline")
    return data


#: a YAML input (parameters, names, measurements) is refused past these: its size, the nodes it
#: expands to through aliases (a "billion laughs" document is a few hundred bytes), one scalar's length
MAX_YAML_BYTES = 16 * 1024 * 1024
MAX_YAML_NODES = 2_000_000
MAX_YAML_SCALAR_CHARS = 100_000
MAX_NUMBER_CHARS = 400  # a float64 needs at most ~25 characters; int(...) of 4,300+ digits raises


def excerpt(value: Any, limit: int = 60) -> str:
    """`value` as ``repr`` cut to `limit` characters (for error messages about untrusted values)."""
    text = repr(value) if not isinstance(value, str) else repr(value[:limit + 1])
    return text if len(text) <= limit else text[:limit] + "..."


def _yaml_loader() -> type:
    import yaml

    class Loader(yaml.SafeLoader):
        """PyYAML's safe loader that measures what a document expands to before building it."""

        def construct_document(self, node: Any) -> Any:
            _check_yaml_nodes(node)
            return super().construct_document(node)

    return Loader


def _check_yaml_nodes(root: Any) -> None:
    """`ConfigError`-ready `ValueError` if the node graph expands past the caps (aliases counted as
    often as they are used), refers to itself, or holds an over-long scalar or number."""
    import yaml

    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(node: Any) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise ValueError("an alias refers to the node that holds it (a recursive document)")
        if isinstance(node, yaml.ScalarNode):
            value = node.value
            if len(value) > MAX_NUMBER_CHARS and node.tag in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float"):
                raise ValueError(f"a number of {len(value)} characters at line {node.start_mark.line + 1} "
                                 f"({excerpt(value, 30)}; at most {MAX_NUMBER_CHARS})")
            if len(value) > MAX_YAML_SCALAR_CHARS:
                raise ValueError(f"a value of {len(value)} characters at line {node.start_mark.line + 1} "
                                 f"(at most {MAX_YAML_SCALAR_CHARS})")
            sizes[key] = 1
            return 1
        active.add(key)
        children = node.value if isinstance(node, yaml.SequenceNode) else [x for kv in node.value for x in kv]
        total = 1
        for child in children:
            total += size(child)
            if total > MAX_YAML_NODES:
                raise ValueError(f"it expands to more than {MAX_YAML_NODES:,} values (aliases used over and over?)")
        active.discard(key)
        sizes[key] = total
        return total

    size(root)


def read_yaml(path: Path, *, what: str, error: type[Exception] = InputFileError, limit: int = MAX_YAML_BYTES) -> Any:
    """A YAML file (safe types only) read with limits: its size, what its aliases expand to, the length
    of a scalar and of a number; anything past them, or not YAML, is one `error` line naming `path`."""
    import yaml

    data = read_bytes(path, limit=limit, what=what)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise error(f"{path} is not a text (YAML) file; expected a {what}") from None
    try:
        return yaml.load(text, Loader=_yaml_loader())  # noqa: S506 - a SafeLoader subclass
    except ValueError as exc:  # our caps, and int() past Python's digit limit
        raise error(f"{path} is refused as a {what}: {str(exc)[:160]}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(exc, "problem", None)
        raise error(f"{path} is not valid YAML{where}{': ' + str(problem)[:80] if problem else ''}") from None
    except RecursionError:
        raise error(f"{path} nests too deeply to be a {what}") from None


def read_json(path: Path, *, missing: str) -> Any:
    """A JSON file; `missing` is the error message when it does not exist."""
    if not Path(path).exists():
        raise InputFileError(missing)
    data = read_bytes(path, what="JSON file")
    try:
        return json.loads(data.decode("utf-8"))
    except json.JSONDecodeError as exc:
        raise InputFileError(f"{path} is not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except UnicodeDecodeError:
        raise InputFileError(f"{path} is not a UTF-8 text file (expected JSON)") from None
    except RecursionError:
        raise InputFileError(f"{path} nests too deeply to be a JSON document of this pipeline") from None


def describe_validation_error(exc: ValidationError) -> str:
    """The first problem of a failed validation, as ``key a.b: what`` (and how many more)."""
    errors = exc.errors()
    first = errors[0]
    where = ".".join(str(x) for x in first["loc"])
    msg = first["msg"].removeprefix("Value error, ")
    got = first.get("input")
    shown = "" if first["type"] in ("missing", "value_error") or isinstance(got, (dict, list)) \
        else f" (got {str(got)[:40]!r})"
    more = f", and {len(errors) - 1} more problem(s)" if len(errors) > 1 else ""
    if first["type"] == "missing":
        return f"no key {where!r}{more}"
    return f"{'key ' + where + ': ' if where else ''}{msg}{shown}{more}"


def parse_document(cls: type[D], data: Any, source: str) -> D:
    """A document from decoded JSON; `InputFileError` naming `source` and the first bad key.

    A document without ``format`` is read as the current version (and must then validate as one);
    one of another format or version is refused."""
    if not isinstance(data, dict):
        raise InputFileError(f"{source} is not a {cls.WHAT} (expected a JSON object as written by {cls.WRITER}, "
                             f"got {type(data).__name__})")
    fmt = data.get("format")
    if fmt is not None and fmt != cls.FORMAT:
        raise InputFileError(f"{source} is not a {cls.WHAT} (its format is {str(fmt)[:40]!r}, expected "
                             f"{cls.FORMAT!r}, written by {cls.WRITER})")
    version = data.get("format_version")
    if version is not None and version != cls.VERSION:
        raise InputFileError(f"{source}: format_version is {str(version)[:20]}, this pipeline reads version "
                             f"{cls.VERSION} of a {cls.WHAT}; rerun {cls.WRITER}")
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        raise InputFileError(f"{source}: {describe_validation_error(exc)} (expected a {cls.WHAT} as written by "
                             f"{cls.WRITER})") from None


def read_document(path: Path, cls: type[D], *, missing: str | None = None) -> D:
    """A document of type `cls` from `path`, checked against its contract."""
    data = read_json(path, missing=missing or f"{path}: no such file; {cls.WRITER} writes it")
    return parse_document(cls, data, str(path))


def read_table(path: Path, required: pa.Schema) -> pa.Table:
    """Read a Parquet table and check that it has the required columns with their types."""
    regular_file(path, "table")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise InputFileError(f"{path} is not a readable Parquet table: {str(exc).splitlines()[0]}") from None
    missing = [f.name for f in required if f.name not in table.schema.names]
    if missing:
        raise InputFileError(f"{path} lacks column(s) {', '.join(missing)}")
    for f in required:
        if not table.schema.field(f.name).type.equals(f.type):
            raise InputFileError(f"{path}: column {f.name} is {table.schema.field(f.name).type}, expected {f.type}")
    return table


def file_digest(path: Path) -> str:
    """sha256 of a file's content (a directory: of its files in name order)."""
    h = hashlib.sha256()
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [regular_file(path)]
    for f in files:
        try:
            with open(f, "rb") as stream:
                for block in iter(lambda: stream.read(1 << 20), b""):
                    h.update(block)
        except OSError as exc:
            raise InputFileError(f"cannot read {f}: {exc.strerror or exc}") from None
    return h.hexdigest()


def digests(directory: Path, names: Iterable[str]) -> dict[str, str]:
    return {n: file_digest(Path(directory) / n) for n in names}


def check_writable(path: Path) -> None:
    """That `path` can be written (its directory made, and writable): checked before a stage's work,
    so that an unwritable place fails at once rather than after it."""
    parent = Path(path).parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {path}: {parent} is not writable")


def check_run_directory(out: Path, *, own: Iterable[str], document: str, cls: type[Document],
                        input_sha256: str | None, force: bool, what: str) -> None:
    """Whether a stage may write its outputs into `out`.

    The rule: a new or empty directory, or one holding this stage's own outputs (`own` file names)
    made from the same input (`document`'s ``provenance.input_sha256``), is written (derived data is
    replaced); outputs made from another input are replaced only with `force`; a directory holding
    other files is never written into."""
    out = Path(out)
    if not out.exists():
        check_writable(out)
        return
    if not out.is_dir():
        raise OutputError(f"{out} exists and is not a directory")
    check_writable(out / "x")
    names = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    if not names:
        return
    foreign = sorted(names - set(own))
    if foreign:
        raise OutputError(f"{out} holds other files ({', '.join(foreign[:3])}); give an empty or new directory "
                          f"for {what}")
    try:
        old = parse_document(cls, read_json(out / document, missing=""), str(out / document))
        old_input = getattr(getattr(old, "provenance", None), "input_sha256", None)
        old_name = getattr(getattr(old, "provenance", None), "input", "?")
    except InputFileError:
        old, old_input, old_name = None, None, "?"
    if old is not None and input_sha256 is not None and old_input == input_sha256:
        return
    if not force:
        was = "outputs it cannot read" if old is None else f"those of {old_name}"
        raise OutputError(f"{out} already holds {what} ({was}); pass --force to replace it")
