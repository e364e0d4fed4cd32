"""A second driver for the lease tests: ``python -m tests.lease_holder STORE JOB_ID [take-stale]``.

Takes the store's lock (with ``take-stale``: a stale one too), prints ``held``, then checks its
lease ten times a second until stdin closes, and prints how it ended: ``released`` (exit 0),
``lost: ...`` (exit 3) or ``locked: ...`` (exit 2, the lock was not taken).
"""

from __future__ import annotations

import sys
import threading
import time

from depfusion.service.lease import JobLockedError, LeaseLost, acquire
from depfusion.storage.store import open_store


def main(argv) -> int:
    store = open_store(argv[0], "r+")
    try:
        lease = acquire(store, argv[1], take_stale="take-stale" in argv[2:])
    except JobLockedError as exc:
        print(f"locked: {exc}", flush=True)
        return 2
    print("held", flush=True)
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    try:
        while True:
            lease.check()  # (also once more after stdin closed: a holder that was stopped learns it lost)
            if done.is_set():
                break
            time.sleep(0.1)
    except LeaseLost as exc:
        print(f"lost: {exc}", flush=True)
        return 3
    lease.release()
    print("released", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
