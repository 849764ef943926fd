"""The replay as one offline HTML page: an in-process stand-in for meshcat's server window that keeps the
scene and packs it (gzip, base64) into a page with meshcat's viewer inlined; writing and reading such files."""

from __future__ import annotations

import base64
import dataclasses
import gzip
import html
import json
import os
import re
import struct
from pathlib import Path
from types import ModuleType
from typing import Any

from bandprec.viewer.objects import Camera

__all__ = ["OfflineWindow", "check_output_path", "read_commands", "require_meshcat"]

_INSTALL = "pip install 'bandprec[viz]'"
_COMMANDS_ID = "bandprec-commands"


def require_meshcat() -> ModuleType:
    """The ``meshcat`` module; an ``ImportError`` that says how to install it if it is missing."""
    try:
        import meshcat
        import meshcat.animation
        import meshcat.geometry
        import meshcat.visualizer
    except ImportError as exc:
        raise ImportError(f"the HTML replay needs the meshcat package ({exc}): {_INSTALL}") from None
    return meshcat


def check_output_path(path: str | os.PathLike[str]) -> Path:
    """``path`` as a :class:`Path` if a file can be written there: its folder exists and is writable and
    it is not a folder itself (a ``ValueError`` says which is not so)."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"cannot write the replay to {p}: it is a directory (give a file name, e.g. {p / 'replay.html'})")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"cannot write the replay to {p}: the directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ValueError(f"cannot write the replay to {p}: no write permission")
    return p


def read_commands(path: str | os.PathLike[str]) -> list[dict]:
    """The meshcat commands embedded in a replay file, decoded (for tests and inspection)."""
    import umsgpack

    text = Path(path).read_text(encoding="utf-8")
    match = re.search(rf'<script type="application/json" id="{_COMMANDS_ID}">(.*?)</script>', text, re.S)
    if match is None:
        raise ValueError(f"{path} is not a bandprec replay (no embedded scene)")
    meta = json.loads(match.group(1))
    blob = base64.b64decode(meta["data"])
    if meta["compressed"]:
        blob = gzip.decompress(blob)
    commands, i = [], 0
    while i < len(blob):
        (n,) = struct.unpack_from("<I", blob, i)
        commands.append(umsgpack.unpackb(blob[i + 4: i + 4 + n]))
        i += 4 + n
    return commands


class OfflineWindow:
    """A meshcat window that keeps the scene in memory, as meshcat's server does, and writes it as static
    HTML (``Visualizer.static_html()``) without a server: the viewer's JavaScript inlined, the commands
    packed into the page."""

    def __init__(self) -> None:
        self.nodes: dict[str, dict[str, Any]] = {}
        self.animation: bytes | None = None
        self.options: dict[str, Any] = {}

    def _node(self, path: str) -> dict[str, Any]:
        """The scene node at ``path``: its object, properties and transform (packed commands)."""
        return self.nodes.setdefault(path, {"object": None, "properties": [], "transform": None})

    def send(self, command: Any) -> None:
        """Keep a meshcat command as meshcat's server would: the latest object and transform per node."""
        import umsgpack

        data = command.lower()
        kind, path = data["type"], data.get("path", "")
        packed = umsgpack.packb(data)
        if kind == "set_object":
            node = self._node(path)
            node["object"], node["properties"] = packed, []
        elif kind == "set_transform":
            self._node(path)["transform"] = packed
        elif kind == "set_property":
            self._node(path)["properties"].append(packed)
        elif kind == "set_animation":
            self.animation = packed
        elif kind == "delete":
            for key in [k for k in self.nodes if k == path or k.startswith(path.rstrip("/") + "/")]:
                del self.nodes[key]
        else:
            raise ValueError(f"meshcat command {kind!r} is not supported in a static replay")

    def has_object(self, path: str) -> bool:
        """Whether the node at ``path`` holds an object."""
        return path in self.nodes and self.nodes[path]["object"] is not None

    def get_image(self) -> Any:  # pragma: no cover - there is no browser to capture
        raise RuntimeError("a static replay has no browser to capture an image from")

    def get_scene(self) -> str:
        """The page with the scene packed into it (``Visualizer.static_html()`` calls this)."""
        blobs = []
        for node in self.nodes.values():
            for packed in ([node["object"]] if node["object"] is not None else []) + node["properties"] + (
                [node["transform"]] if node["transform"] is not None else []
            ):
                blobs.append(struct.pack("<I", len(packed)) + packed)
        if self.animation is not None:
            blobs.append(struct.pack("<I", len(self.animation)) + self.animation)
        blob = b"".join(blobs)
        compress = bool(self.options.get("compress", True))
        if compress:
            blob = gzip.compress(blob, compresslevel=6, mtime=0)
        scene = _script_json({"compressed": compress, "data": base64.b64encode(blob).decode("ascii")})
        return _page(scene, self.options)


def _viewer_js() -> str:
    """meshcat's viewer script (three.js and all), to inline."""
    import meshcat

    path = Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js"
    if not path.is_file():
        raise ImportError(f"the meshcat package lacks its viewer ({path}): reinstall it, {_INSTALL}")
    text = path.read_text(encoding="utf-8")
    if re.search(r"</script", text, re.I):  # pragma: no cover - would end the inline script early
        raise ValueError("meshcat's viewer script cannot be inlined")
    return text


_STYLE = """
body { margin: 0; overflow: hidden; font: 13px/1.4 sans-serif; }
#meshcat-pane { width: 100vw; height: 100vh; overflow: hidden; }
#bandprec-caption { position: absolute; left: 10px; top: 8px; padding: 4px 8px; color: #222;
  background: rgba(255, 255, 255, 0.7); border-radius: 4px; pointer-events: none; }
"""

# Runs after meshcat's viewer is created: unpacks and applies the scene, sets the camera
# (orbiting the target), then seeks to the time in the URL fragment (#t=0.8, gui=0 hides the controls).
_SCRIPT = r"""
(function () {
  var options = %(options)s;
  var caption = document.getElementById("bandprec-caption");
  var params = new URLSearchParams(location.hash.slice(1));
  function setCamera(c) {
    // meshcat's scene turns z up into three.js's y up, and the camera's parent turns it back:
    // the camera and its orbit target live in three.js's frame, (x, y, z) -> (x, z, -y)
    var camera = viewer.camera;
    camera.fov = c.fov;
    camera.position.set(c.position[0], c.position[2], -c.position[1]);
    viewer.controls.target.set(c.target[0], c.target[2], -c.target[1]);
    viewer.controls.update();
    viewer.set_3d_pane_size();
  }
  function apply(bytes) {
    var view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    for (var i = 0; i < bytes.length;) {
      var n = view.getUint32(i, true);
      viewer.handle_command_bytearray(bytes.subarray(i + 4, i + 4 + n));
      i += 4 + n;
    }
  }
  function ready() {
    setCamera(options.camera);
    var animator = viewer.animator;
    if (params.get("grid") === "0") { viewer.set_property(["Grid"], "visible", false); }
    if (params.get("gui") === "0") { viewer.gui.domElement.style.display = "none"; }
    else { viewer.gui.open(); viewer.gui.__folders["Scene"].close(); }
    if (params.has("t")) {
      var t = parseFloat(params.get("t"));
      animator.pause();
      animator.seek(t);
      animator.display_progress(t);
    }
    window.addEventListener("keydown", function (e) {
      if (e.code === "Space") { animator.playing ? animator.pause() : animator.play(); e.preventDefault(); }
    });
    (function tick() {
      caption.textContent = options.title + "   t = " + animator.time.toFixed(3) + " s";
      requestAnimationFrame(tick);
    })();
    viewer.set_dirty();
    document.body.setAttribute("data-replay-ready", "1");
  }
  var scene = JSON.parse(document.getElementById("%(commands_id)s").textContent);
  var raw = Uint8Array.from(atob(scene.data), function (c) { return c.charCodeAt(0); });
  if (!scene.compressed) { apply(raw); ready(); return; }
  if (typeof DecompressionStream === "undefined") {
    caption.textContent = "This browser cannot unpack the scene (no DecompressionStream): write it with compress=False.";
    return;
  }
  var stream = new Blob([raw]).stream().pipeThrough(new DecompressionStream("gzip"));
  new Response(stream).arrayBuffer().then(function (buffer) { apply(new Uint8Array(buffer)); ready(); });
})();
"""


def _script_json(value: Any) -> str:
    """``value`` as JSON that is inert inside a ``<script>`` element: ``<``, ``>`` and ``&`` (which only strings can hold)
    as ``\\u`` escapes, so that no ``</script>`` ends it early and no ``<!--`` (with a ``<script``, as in a run directory
    named ``x<!--<script>``) turns the rest of the page into script; non-ASCII is escaped by ``json.dumps`` too."""
    return json.dumps(value).replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _page(scene: str, options: dict[str, Any]) -> str:
    """The HTML page: the packed ``scene``, meshcat's viewer, and the script that applies the scene and ``options``."""
    title = str(options.get("title", "replay"))
    settings = {"title": title, "camera": options.get("camera") or dataclasses.asdict(Camera((3.0, -3.0, 2.0), (0.0, 0.0, 0.5)))}
    script = _SCRIPT % {"options": _script_json(settings), "commands_id": _COMMANDS_ID}
    return (
        "<!DOCTYPE html>\n<html>\n<head>\n<meta charset=\"utf-8\">\n"
        f"<title>{html.escape(title)}</title>\n<style>{_STYLE}</style>\n</head>\n<body>\n"
        "<div id=\"meshcat-pane\"></div>\n<div id=\"bandprec-caption\"></div>\n"
        f"<script type=\"application/json\" id=\"{_COMMANDS_ID}\">{scene}</script>\n"
        f"<script>\n{_viewer_js()}\n</script>\n"
        "<script>\nvar viewer = new MeshCat.Viewer(document.getElementById(\"meshcat-pane\"));\n</script>\n"
        f"<script>{script}</script>\n</body>\n</html>\n"
    )

