"""A helper process of :class:`bandprec.workers.BatchWorkers` (run as a script).

Pickled tuples on stdin, one pickled reply per message on stdout:
("init", sys_path, pickled_callable) → ("ok",); ("run", args) → ("ok", callable(*args)).
Any exception is replied as ("error", text, exception) (the exception itself only if it
pickles). The process ends at the end of its input.
"""

import pickle
import sys
import traceback


def main() -> None:
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # stray prints must not corrupt the reply stream
    fn = None
    while True:
        try:
            msg = pickle.load(stdin)
        except EOFError:
            break
        try:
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
        stdout.write(data)
        stdout.flush()


if __name__ == "__main__":
    main()
