"""Frame image files: PNG encoding and decoding, the image lists readers take, the image folders exports write.

Frames are 8-bit (or 16-bit) PNG, grey ``(H, W)`` or RGB ``(H, W, 3)`` in memory (OpenCV's BGR only on disk);
:func:`encode_frame_png` gives the same bytes for the same pixels (fixed compression level), so renders and
exports are reproducible. Readers list a folder's images in name order (:func:`image_list`, the order DSO
reads them). Exports write 8-bit grey frames (:func:`write_image_folder`, :func:`write_image_zip`) and skip
images already written from the same source (an interrupted export resumes).
"""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np

from bslam.errors import FileFormatError, InputError
from bslam.fsutil import atomic_output, atomic_write_bytes

__all__ = [
    "IMAGE_SUFFIXES",
    "encode_frame_png",
    "write_frame_png",
    "read_png",
    "decode_image",
    "image_list",
    "stored_size",
    "png_header",
    "png_is_gray8",
    "gray8",
    "up_to_date",
    "export_frame_bytes",
    "write_image_folder",
    "write_image_zip",
    "export_names",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")


def encode_frame_png(img: np.ndarray, path=None) -> bytes:
    """PNG bytes (deterministic) of an 8-bit or 16-bit (H,W) or (H,W,3) RGB image; ``path`` names it in errors."""
    import cv2

    img = np.asarray(img)
    if img.dtype not in (np.uint8, np.uint16):
        raise FileFormatError(f"frame must be uint8 or uint16, got {img.dtype}", path)
    if img.ndim == 3:
        img = img[..., ::-1]  # RGB -> OpenCV's BGR
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise FileFormatError("PNG encoding failed", path)
    return buf.tobytes()


def write_frame_png(path, img: np.ndarray) -> Path:
    """Encode an 8-bit (H,W) or (H,W,3) RGB image as PNG (deterministic bytes) and write atomically."""
    return atomic_write_bytes(path, encode_frame_png(img, path))


def read_png(path, gray: bool | None = None) -> np.ndarray:
    """Read a PNG as uint8/uint16; ``gray=True`` converts RGB to grayscale, ``False`` keeps channels (RGB order).

    Alpha is dropped (grey + alpha reads as grey)."""
    import cv2

    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError("cannot read image (missing or corrupt)", path)
    return _channels(img, gray)


def decode_image(data: bytes, gray: bool | None = None, source=None) -> np.ndarray:
    """:func:`read_png` for encoded image bytes (PNG, JPEG, ...; e.g. a zip member); ``source`` names it in errors."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError("cannot decode image (corrupt or not an image)", source)
    return _channels(img, gray)


def _channels(img: np.ndarray, gray: bool | None) -> np.ndarray:
    """OpenCV's decoded BGR(A)/grey(+alpha) -> grey or RGB (see :func:`read_png`)."""
    import cv2

    if img.ndim == 3 and img.shape[2] <= 2:  # grey (+ alpha)
        img = img[..., 0]
    elif img.ndim == 3:
        img = img[..., :3][..., ::-1]
        if gray:
            img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img)


def image_list(folder: Path) -> list[Path]:
    """The image files of ``folder`` (by suffix, :data:`IMAGE_SUFFIXES`) in name order."""
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def stored_size(path) -> tuple[int, int]:
    """``(width, height)`` of an image file."""
    img = read_png(path, gray=False)
    return img.shape[1], img.shape[0]


# ----------------------------------------------------------------------------- exported image folders

def png_header(path: Path) -> tuple[int, int, int, int] | None:
    """``(width, height, bit depth, colour type)`` from a PNG's IHDR, ``None`` if it is no readable PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
    except OSError:
        return None
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return struct.unpack(">IIBB", head[16:26])


def png_is_gray8(path: Path) -> bool:
    """True if the PNG's header says 8-bit greyscale (colour type 0, bit depth 8)."""
    h = png_header(path)
    return h is not None and h[2] == 8 and h[3] == 0


def gray8(img: np.ndarray) -> np.ndarray:
    """8-bit grey of a uint8/uint16 grey or RGB image (RGB via OpenCV's Rec.601 weights)."""
    import cv2

    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    if img.dtype == np.uint16:
        img = np.round(img.astype(np.float64) / 257.0).astype(np.uint8)  # 65535 -> 255
    return np.ascontiguousarray(img)


def up_to_date(dst: Path, src: Path, size: tuple[int, int] | None = None) -> bool:
    """``dst`` exists, is not older than ``src`` and (``size`` given) is a PNG of that ``(width, height)``:
    an export of another crop (or none) in the same folder is rewritten, never reused."""
    try:
        d = dst.stat()
    except FileNotFoundError:
        return False
    if not (d.st_size > 0 and d.st_mtime_ns >= src.stat().st_mtime_ns):
        return False
    if size is not None:
        h = png_header(dst)
        return h is not None and (h[0], h[1]) == tuple(size)
    return True


def export_frame_bytes(seq, k: int, crop: tuple[int, int, int, int] | None = None) -> bytes:
    """PNG bytes of frame ``k`` as 8-bit grey (the file itself when it already is and ``crop`` is ``None``).

    The frame is decoded first, as ``bslam vo`` reads it: a truncated or corrupt PNG, or one of another
    size than ``camera.json``, raises :class:`FileFormatError` naming the file instead of being copied.
    ``crop = (x0, y0, width, height)`` keeps only that pixel window.
    """
    src = seq.frame_path(k)
    img = seq.load_frame(k, gray=False)
    if crop is None and seq.frames_as_stored and png_is_gray8(src):  # (a dataset reader may undistort the file)
        return src.read_bytes()
    import cv2

    if crop is not None:
        x0, y0, w, h = crop
        img = img[y0:y0 + h, x0:x0 + w]
    img = gray8(img)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise FileFormatError("PNG encoding failed", src)
    return buf.tobytes()


def write_image_folder(seq, folder: Path, names: list[str],
                       crop: tuple[int, int, int, int] | None = None) -> Path:
    """Frames as ``folder/<name>.png`` (8-bit grey; only the ``crop`` window when given). Removes stale ``.png``
    files DSO would also read."""
    folder.mkdir(parents=True, exist_ok=True)
    wanted = {f"{n}.png" for n in names}
    for entry in folder.iterdir():
        if entry.name in wanted:
            continue
        if entry.is_file() and (entry.suffix.lower() == ".png" or entry.name.endswith(".tmp")):
            entry.unlink()  # a previous, longer export or an interrupted atomic write
        else:
            raise InputError(f"{folder}: unexpected entry {entry.name!r}; the image folder must hold only "
                             "the exported frames (readers take every entry)")
    size = (crop[2], crop[3]) if crop is not None else (seq.camera.width, seq.camera.height)
    for k, n in enumerate(names):
        dst = folder / f"{n}.png"
        if up_to_date(dst, seq.frame_path(k), size):
            continue
        if not seq.frame_path(k).exists():
            raise FileFormatError("frame missing (incomplete render)", seq.frame_path(k))
        atomic_write_bytes(dst, export_frame_bytes(seq, k, crop))
    return folder


def write_image_zip(seq, zip_path: Path, names: list[str],
                    crop: tuple[int, int, int, int] | None = None) -> Path:
    """All frames as ``<name>.png`` members of an uncompressed zip (PNG is compressed already)."""
    with atomic_output(zip_path) as tmp:  # fsync, plain file mode, rename; removed on failure
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as z:
            for k, n in enumerate(names):
                info = zipfile.ZipInfo(f"{n}.png", date_time=(1980, 1, 1, 0, 0, 0))  # fixed date: same bytes
                z.writestr(info, export_frame_bytes(seq, k, crop))
    return zip_path


def export_names(n: int) -> list[str]:
    """Image names of ``n`` exported frames: zero padded to 6 digits or more (they sort as DSO reads them)."""
    width = max(6, len(str(n - 1)))
    return [f"{k:0{width}d}" for k in range(n)]
