"""Named sections of a generated Markdown page, so that several benchmark scripts can share one page."""

from __future__ import annotations

from pathlib import Path


def write_section(path: str | Path, name: str, body: str, title: str = "") -> str:
    """Put ``body`` between ``<!-- begin NAME -->`` and ``<!-- end NAME -->`` in the page; returns the page.

    The section replaces an earlier one of the same name, or is appended (a new page starts with ``title``).
    """
    path = Path(path)
    begin, end = f"<!-- begin {name} (generated; do not edit) -->", f"<!-- end {name} -->"
    block = f"{begin}\n{body.strip()}\n{end}\n"
    page = path.read_text() if path.exists() else (f"{title}\n\n" if title else "")
    if begin in page and end in page:
        head, rest = page.split(begin, 1)
        tail = rest.split(end, 1)[1].lstrip("\n")
        page = head + block + ("\n" + tail if tail else "")
    else:
        page = page.rstrip("\n") + ("\n\n" if page.strip() else "") + block
    path.write_text(page)
    return page


def publish(lines: list[str], out: str | Path | None, name: str) -> str:
    """Print the section ``lines`` and, with ``out``, write it into that page as section ``name``; returns its text."""
    text = "\n".join(lines)
    print(text)
    if out:
        write_section(out, name, text)
    return text


def heading(title: str, script: str, arguments: str, out: str | Path | None) -> list[str]:
    """A section's first lines: its title and the command that regenerates it."""
    command = f"    .venv/bin/python benchmarks/{script} {arguments}" + (f" --out {out}" if out else "")
    return [f"## {title}", "", "Regenerate with", "", command, ""]
