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
