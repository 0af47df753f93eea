"""Large buffers reused from one radius index to the next (fresh memory costs a page
fault every 4 KiB, as much as the build itself), asked of Linux in small pages."""

from __future__ import annotations

import ctypes
import sys

import numpy as np


def _no_huge_pages(buf: np.ndarray) -> None:
    """Ask Linux for small pages for a fresh buffer. NumPy asks for transparent huge
    pages for large arrays; the kernel then compacts memory to find them at the first
    touch, 3 to 8 times slower than small pages here (1 GB: 1.2-2.8 s against 0.36 s).
    A buffer that is reused gains nothing from them afterwards."""
    if _MADVISE is None or buf.nbytes < (1 << 22):
        return
    start = -(-buf.ctypes.data // 4096) * 4096
    end = (buf.ctypes.data + buf.nbytes) // 4096 * 4096
    if end > start:
        _MADVISE(ctypes.c_void_p(start), ctypes.c_size_t(end - start), 15)  # MADV_NOHUGEPAGE


try:
    _MADVISE = ctypes.CDLL(None, use_errno=True).madvise if sys.platform.startswith("linux") else None
except (OSError, AttributeError):
    _MADVISE = None


class _Arena:
    """Large buffers handed from released indexes to the next ones.

    A run builds one index after another of about the same size; fresh memory costs a
    page fault every 4 KiB (on a virtual machine, many microseconds each), which is as
    much as the build itself. A released index gives its buffer back here (at most
    ``keep`` buffers are kept)."""

    def __init__(self, keep: int = 4):
        self.keep = keep
        self._free: list = []

    def take(self, nbytes: int) -> np.ndarray:
        """A uint8 buffer of at least ``nbytes`` (the smallest free one that fits, unless
        it is more than twice that large)."""
        fits = [b for b in self._free if nbytes <= b.nbytes <= 2 * nbytes + (1 << 20)]
        if fits:
            buf = min(fits, key=lambda b: b.nbytes)
            self._free = [b for b in self._free if b is not buf]
            return buf
        # a little room, so that the next index of about this size fits
        buf = np.empty(max(int(nbytes * 1.125), 1), np.uint8)
        _no_huge_pages(buf)
        return buf

    def give(self, buf: np.ndarray) -> None:
        self._free.append(buf)
        del self._free[:-self.keep]

    def carve(self, buf: np.ndarray, specs: list) -> list:
        """Arrays of (shape, dtype) laid out back to back (64-byte aligned) in ``buf``."""
        out, at = [], 0
        for shape, dtype in specs:
            dtype = np.dtype(dtype)
            size = int(np.prod(shape)) * dtype.itemsize
            out.append(buf[at:at + size].view(dtype).reshape(shape))
            at += (size + 63) // 64 * 64
        return out

    @staticmethod
    def nbytes(specs: list) -> int:
        return sum((int(np.prod(shape)) * np.dtype(dtype).itemsize + 63) // 64 * 64 for shape, dtype in specs)


_ARENA = _Arena()
