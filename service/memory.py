"""How the fusion's processes take memory from the OS and give it back.

Two settings, applied by every task (``service.tasks._task_resources``) and by
the command line:

- :func:`small_pages`: numpy asks the kernel to back every array of 4 MB or
  more with transparent huge pages (``madvise(MADV_HUGEPAGE)``). A huge page
  needs 2 MB of free physical memory in one piece. A virtual machine with
  virtio-balloon free page reporting (a Firecracker VM, e.g., reports
  free blocks of 2 MB and more, ``page_reporting_order`` 9) hands exactly
  such blocks back to its host once they have stayed free for a moment, so
  each huge page's first touch waits for the host to supply 512 pages. On a
  2-core VM of that kind (docs/service.md, "Memory") a fresh 400 MB array takes 3.4 to 3.9 s to
  fill with huge pages and 0.15 s without; the thesis-scale iteration 1 on
  the local cluster takes 28.5 / 28.9 s with them and 21.5 / 23.6 s without
  (two 10-iteration runs: 5% and 24% less time in all).
  On machines without that reporting, huge pages save TLB misses in large
  scans; the fusion's hot loops (the solver's sweeps) measure the same with
  and without them, and their buffers never have them
  (``workers.depth._normal_kernels.empty``).
- :func:`trim_in_worker`: hands the memory a finished task freed back to the
  OS, in distributed workers only.
"""

from __future__ import annotations

import ctypes
import sys

__all__ = ["small_pages", "trim_in_worker"]


def _hugepage_switch():
    """numpy's process-wide switch for its huge-page advice (the setting behind ``NUMPY_MADVISE_HUGEPAGE``)."""
    try:
        from numpy._core import multiarray  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray
    return getattr(multiarray, "_set_madvise_hugepage", None)


_SET_HUGEPAGE = _hugepage_switch()


def small_pages() -> bool:
    """Stop numpy advising transparent huge pages for new arrays in this process (module docstring).

    Idempotent and cheap (it sets one flag). Returns whether the advice was on
    before; False where numpy has no such switch.
    """
    if _SET_HUGEPAGE is None:  # pragma: no cover - numpy without the switch
        return False
    return bool(_SET_HUGEPAGE(False))


def trim_in_worker() -> None:
    """In a distributed worker process, hand the memory the task freed back to the OS (glibc ``malloc_trim``).

    The local cluster's workers run without the nanny's
    ``MALLOC_TRIM_THRESHOLD_`` (its 64 KB pinned glibc's mmap threshold there,
    so every camera-sized array page-faulted in) and with a 4 MB mmap
    threshold instead (``service.cluster.MMAP_THRESHOLD``), so glibc keeps
    freed heap pages below it: before the trim, an idle worker held the
    memory of its last task (an equations task, about 1 GB at thesis scale)
    while the other ran the depth task, and the cluster's processes together
    peaked at 3.9 GB. One trim when a task ends costs a few ms; the next task
    faults its pages in afresh. In dask's in-process schedulers the process
    is shared by the running tasks, and nothing is done.
    """
    distributed = sys.modules.get("distributed")
    if distributed is None or _LIBC is None:
        return
    try:
        distributed.get_worker()
    except ValueError:  # not in a worker
        return
    _LIBC.malloc_trim(0)


def _load_libc():
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
        return libc
    except (OSError, AttributeError):  # not glibc
        return None


_LIBC = _load_libc()
