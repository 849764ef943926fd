"""A helper process of :class:`bandprec.layer.workers.BatchWorkers` (run as a script).

Messages on stdin, one reply per message on stdout, each framed as a header (request
number, length; ``>QQ``) and the pickled tuple: ("init", sys_path, pickled_callable) →
("ok", None); ("run", args) → ("ok", callable(*args)). The reply carries the request's
number. Any exception is replied as ("error", text, exception) (the exception itself only
if it pickles). The process ends at the end of its input (exit code 0), quietly also when
the input ends in the middle of a message or its output has gone (the parent ended; exit
code 1). It ignores SIGINT:
a terminal's Ctrl-C is for the parent, which ends its helpers when it needs to.
"""

import os
import pickle
import signal
import struct
import sys
import traceback

HEADER = struct.Struct(">QQ")


def read_message(stdin) -> tuple[int, bytes] | None:
    """The next request number and message; None at the end of the input; EOFError if it ends inside one."""
    header = stdin.read(HEADER.size)
    if not header:
        return None
    if len(header) < HEADER.size:
        raise EOFError
    number, size = HEADER.unpack(header)
    data = stdin.read(size)
    if len(data) < size:
        raise EOFError
    return number, data


def write_all(fd: int, data: bytes) -> None:
    """Write ``data`` to file descriptor ``fd`` unbuffered (nothing is left to flush at exit)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stdin, out = sys.stdin.buffer, sys.stdout.fileno()
    sys.stdout = sys.stderr  # stray prints must not corrupt the reply stream
    fn = None
    while True:
        try:
            msg = read_message(stdin)
        except EOFError:  # the parent ended while sending
            return 1
        if msg is None:
            return 0
        number, data = msg
        try:
            msg = pickle.loads(data)
            if msg[0] == "init":
                sys.path[:0] = [p for p in msg[1] if p not in sys.path]
                fn = pickle.loads(msg[2])
                reply = ("ok", None)
            else:
                reply = ("ok", fn(*msg[1]))
        except Exception as exc:
            reply = ("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=-3)}", exc)
        try:
            data = pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # an exception that does not pickle travels as text
            data = pickle.dumps(reply[:2], protocol=pickle.HIGHEST_PROTOCOL)
        try:
            write_all(out, HEADER.pack(number, len(data)) + data)
        except OSError:  # the parent has gone
            return 1


if __name__ == "__main__":
    sys.exit(main())
