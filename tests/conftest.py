"""Shared pytest setup.

Tests run torch single-threaded: on small CI / 2-core machines that are shared with other jobs,
intra-op threading of the small float64 kernels here is 10-50x *slower* than one thread
(oversubscription), and one thread also makes floating-point reductions reproducible.
"""

import torch

torch.set_num_threads(1)


def fill_the_disk(monkeypatch):
    """Make bayesense's writes fail as on a full disk (the tests cannot mount a small tmpfs): a file
    opened for writing by the JSON, table and report writers raises OSError(ENOSPC) on write (the
    file itself is made, as on a real full disk), and safetensors' save raises the SafetensorError it
    raises then. Reads are untouched."""
    import builtins
    import errno
    import os
    import pathlib

    import safetensors
    import safetensors.torch

    from bayesense import report, tables

    real_open = builtins.open

    class Full:
        def __init__(self, f):
            self.f = f

        def write(self, *_a, **_k):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def close(self):
            self.f.close()

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    def full_open(file, mode="r", *a, **k):
        f = real_open(file, mode, *a, **k)
        return Full(f) if any(c in mode for c in "wax+") else f

    def full_write_text(self, *a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def full_save_file(*a, **k):
        raise safetensors.SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    for module in (report, tables):
        monkeypatch.setattr(module, "open", full_open, raising=False)
    monkeypatch.setattr(pathlib.Path, "write_text", full_write_text)
    monkeypatch.setattr(safetensors.torch, "save_file", full_save_file)
