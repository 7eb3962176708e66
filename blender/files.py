"""The files the command line reads and writes, checked before any work starts, so
that a wrong path costs nothing and changes nothing: is a .blend one (and which
Blender saved it), can an output file or folder be written.

Each check raises ``FileError`` (a ``core.errors.PRTError``) with one line that
names the file and says what to do."""
import os
import re
import tempfile

from ..core.errors import PRTError


class FileError(PRTError):
    """A file or folder that cannot be read or written as asked; nothing has been changed."""


#: How other files begin, to say what a file that is not a .blend is.
_SIGNATURES = (
    (b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"), (b"\x76\x2f\x31\x01", "an OpenEXR image"),
    (b"#?RADIANCE", "a Radiance HDR image"), (b"PK\x03\x04", "a zip archive (a bake part?)"),
    (b"\x93NUMPY", "a NumPy array"), (b"{", "a JSON text"),
)
_GZIP, _ZSTD = b"\x1f\x8b", b"\x28\xb5\x2f\xfd"
#: A .blend header: "BLENDER" + pointer size + endianness + version ("BLENDER-v402"),
#: or since Blender 5.0 "BLENDER" + header size + "-" + format + endianness + version
#: ("BLENDER17-01v0503").
_HEADER = re.compile(rb"BLENDER(?:[_-][vV](\d{3})|\d\d-\d\d[vV](\d{4}))")


def _head(path, size=32):
    """The first ``size`` bytes of a file, decompressed when it is gzip or zstd
    (Blender's compressed .blend); None when the file is zstd and no zstandard
    module is there to read it."""
    with open(path, "rb") as f:
        head = f.read(size)
        if head.startswith(_GZIP):
            import gzip
            f.seek(0)
            try:
                return gzip.GzipFile(fileobj=f).read(size)
            except (OSError, EOFError):
                return b""
        if head.startswith(_ZSTD):
            try:
                import zstandard
            except ImportError:
                return None
            f.seek(0)
            try:
                return zstandard.ZstdDecompressor().stream_reader(f).read(size)
            except zstandard.ZstdError:
                return b""
    return head


def _kind(head):
    return next((what for magic, what in _SIGNATURES if head.startswith(magic)), None)


def file_kind(path):
    """What the file at ``path`` looks like from its first bytes ("a PNG image",
    "a .blend file", ...), or None when it is none of the kinds known here."""
    head = _head(path, 16)
    if head is None or head.startswith(b"BLENDER"):
        return "a .blend file" if head else "a zstd-compressed file (a .blend?)"
    return _kind(head)


def blend_version(path):
    """(major, minor) of the Blender that saved the .blend at ``path``; None when it
    cannot be told (a zstd file without the zstandard module). FileError when the
    path is not a readable .blend file."""
    if not os.path.exists(path):
        raise FileError(f"No such file: '{path}'")
    if os.path.isdir(path):
        raise FileError(f"'{path}' is a folder, not a .blend file")
    try:
        head = _head(path)
    except OSError as exc:
        raise FileError(f"Cannot read '{path}': {exc.strerror or exc}") from None
    if head is None:
        return None
    match = _HEADER.match(head)
    if match is None:
        what = "it is empty" if not head else f"it looks like {_kind(head)}" if _kind(head) else None
        raise FileError(f"'{path}' is not a .blend file" + (f" ({what})" if what else ""))
    number = int(match.group(1) or match.group(2))
    return number // 100, number % 100


def newer_message(path, saved_by, running):
    """The one line for a .blend saved by a newer Blender than this one."""
    return (f"'{path}' was saved by Blender {saved_by}, newer than this Blender ({running}): "
            f"open it with Blender {saved_by} or newer (this one cannot read all of it, and "
            f"saving it here would lose what it cannot read)")


def check_blend(path, running_file_version):
    """Before opening: ``path`` is a .blend file this Blender (file version
    ``running_file_version``, e.g. bpy.app.version_file) can read."""
    saved = blend_version(path)
    if saved is not None and saved > tuple(running_file_version[:2]):
        raise FileError(newer_message(path, "%d.%d" % saved, "%d.%d" % tuple(running_file_version[:2])))


def check_opened(path, file_version, running_file_version):
    """After opening: the file's own version (bpy.data.version) is not newer than
    this Blender's (bpy.app.version_file), down to the file subversion, which
    is where Blender itself starts to warn about loss of data."""
    if tuple(file_version) > tuple(running_file_version):
        raise FileError(newer_message(path, "%d.%d.%d" % tuple(file_version),
                                      "%d.%d.%d" % tuple(running_file_version)))


def _existing_folder(path):
    """The nearest folder at or above ``path`` that exists (the one a later
    makedirs starts from); FileError when a file stands where a folder must be."""
    folder = os.path.abspath(path)
    while not os.path.exists(folder):
        folder = os.path.dirname(folder)
    if not os.path.isdir(folder):
        raise FileError(f"'{folder}' is a file, so no folder can be made there for '{path}'")
    return folder


def _probe(folder, what, path):
    """Whether a file can be made in ``folder`` (the way Blender saves: a new file,
    then a rename): make one and remove it again."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".prt_probe_", dir=folder)
    except OSError as exc:
        raise FileError(f"Cannot write {what} '{path}': the folder '{folder}' is not writable "
                        f"({exc.strerror or exc})") from None
    os.close(fd)
    os.remove(probe)


def check_output_file(path, what, suffix=None):
    """An output file (``what``: the option, e.g. "--output") can be written at
    ``path``: not a folder, with the right ending, in a folder that is (or can be
    made) writable. None is fine (no such output)."""
    if path is None:
        return
    if not str(path).strip():
        raise FileError(f"{what} is empty: give a file name")
    if os.path.isdir(path):
        example = f", e.g. '{os.path.join(path, 'baked' + suffix)}'" if suffix else ""
        raise FileError(f"{what} '{path}' is a folder: give a file name in it{example}")
    if suffix and not str(path).lower().endswith(suffix):
        raise FileError(f"{what} '{path}' does not end in {suffix}: give a {suffix} file name")
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise FileError(f"Cannot write {what} '{path}': the file is read-only")
    _probe(_existing_folder(os.path.dirname(os.path.abspath(path))), what, path)


def check_output_folder(path, what):
    """An output folder (``what``: the option, e.g. "--out") exists as a writable
    folder or can be made."""
    if not str(path).strip():
        raise FileError(f"{what} is empty: give a folder")
    if os.path.exists(path) and not os.path.isdir(path):
        raise FileError(f"{what} '{path}' is a file, not a folder: give a folder")
    _probe(_existing_folder(path), what, path)
