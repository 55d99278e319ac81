"""The ``sfmap`` entry point: Ctrl-C is quiet before and after the command runs.

Loading numpy, OpenCV and h5py takes a while; a Ctrl-C in that time used to print a
``KeyboardInterrupt`` traceback from deep inside an import. Until the command starts, SIGINT
keeps the operating system's default action (the process ends at once, with the shell's
status 130); while it runs, Python's handler is back so that writers remove their temporary
files (:func:`sfmap_tools.cli.app.main` exits 130); once it is done, the default action again.
"""

from __future__ import annotations

import signal


def main() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    import sfmap_format  # noqa: F401 - numpy, h5py: loaded while Ctrl-C just ends the process

    from .app import main as run

    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        run()
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL)


if __name__ == "__main__":
    main()
