"""Small glTF 2.0 files written by the tests: JSON plus one binary buffer, as ``.gltf`` (the
buffer in a data URI) or ``.glb``. Written from the spec, independently of the reader."""

import base64
import json
import struct

import numpy as np

_COMPONENT = {np.dtype(np.float32): 5126, np.dtype(np.uint32): 5125,
              np.dtype(np.uint16): 5123, np.dtype(np.uint8): 5121, np.dtype(np.int16): 5122}
_TYPE = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}


class Gltf:
    """Accumulates a glTF document; ``accessor(array)`` appends data, ``save(path)``."""

    def __init__(self):
        self.doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": []}],
                    "nodes": [], "meshes": [], "accessors": [], "bufferViews": [],
                    "buffers": []}
        self.bin = bytearray()

    def _view(self, data: bytes) -> int:
        while len(self.bin) % 4:
            self.bin.append(0)
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(self.bin),
                                        "byteLength": len(data)})
        self.bin.extend(data)
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, array, dtype=np.float32, normalized=False, mat4=False) -> int:
        a = np.ascontiguousarray(np.asarray(array, dtype))
        width = 16 if mat4 else (1 if a.ndim == 1 else a.shape[1])
        rows = a.reshape(-1, width)
        if mat4:                               # glTF matrices are column-major
            rows = np.ascontiguousarray(a.reshape(-1, 4, 4).transpose(0, 2, 1)).reshape(-1, 16)
        acc = {"bufferView": self._view(rows.tobytes()), "componentType": _COMPONENT[a.dtype],
               "count": len(rows), "type": _TYPE[width]}
        if normalized:
            acc["normalized"] = True
        if a.dtype == np.float32 and width in (1, 3):
            acc["min"] = rows.min(0).tolist()
            acc["max"] = rows.max(0).tolist()
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def sparse_accessor(self, count, indices, values) -> int:
        """A VEC3 float accessor of ``count`` zeros with ``values`` at ``indices``."""
        idx = np.asarray(indices, np.uint16)
        val = np.asarray(values, np.float32).reshape(-1, 3)
        acc = {"componentType": 5126, "count": count, "type": "VEC3",
               "sparse": {"count": len(idx),
                          "indices": {"bufferView": self._view(idx.tobytes()),
                                      "componentType": 5123},
                          "values": {"bufferView": self._view(val.tobytes())}}}
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def mesh(self, positions, faces=None, mode=None, **attributes) -> int:
        prim = {"attributes": {"POSITION": self.accessor(positions)}}
        if faces is not None:
            prim["indices"] = self.accessor(np.asarray(faces).reshape(-1), np.uint16)
        if mode is not None:
            prim["mode"] = mode
        for name, value in attributes.items():
            prim[name] = value
        self.doc["meshes"].append({"primitives": [prim]})
        return len(self.doc["meshes"]) - 1

    def node(self, root=False, **fields) -> int:
        self.doc["nodes"].append(fields)
        i = len(self.doc["nodes"]) - 1
        if root:
            self.doc["scenes"][0]["nodes"].append(i)
        return i

    def animation(self, channels, name=None):
        """``channels``: ``(node, path, times, values, interpolation)`` each."""
        anim = {"channels": [], "samplers": []}
        if name is not None:
            anim["name"] = name
        for node, path, times, values, interp in channels:
            v = np.asarray(values, np.float32)
            anim["samplers"].append({"input": self.accessor(np.asarray(times, np.float32)),
                                     "output": self.accessor(v.reshape(len(v), -1)
                                                             if v.ndim > 1 else v),
                                     "interpolation": interp})
            anim["channels"].append({"sampler": len(anim["samplers"]) - 1,
                                     "target": {"node": node, "path": path}})
        self.doc.setdefault("animations", []).append(anim)

    def texture(self, rgb, uri=None) -> int:
        """A PNG texture of ``rgb (H, W, 3) uint8``: in the buffer, or a file ``uri`` beside
        the document (written by `save`)."""
        import io

        from PIL import Image
        png = io.BytesIO()
        Image.fromarray(np.asarray(rgb, np.uint8)).save(png, format="PNG")
        image = {"uri": uri} if uri else {"bufferView": self._view(png.getvalue()),
                                           "mimeType": "image/png"}
        self.doc.setdefault("images", []).append(image)
        self.files = dict(getattr(self, "files", {}), **({uri: png.getvalue()} if uri else {}))
        self.doc.setdefault("textures", []).append({"source": len(self.doc["images"]) - 1})
        return len(self.doc["textures"]) - 1

    def save(self, path, external_buffer=None):
        """Write ``path`` (``.glb``, or ``.gltf`` with the buffer in a data URI or in the
        file ``external_buffer`` beside it)."""
        import os
        path = str(path)
        from urllib.parse import unquote
        for uri, data in getattr(self, "files", {}).items():
            with open(os.path.join(os.path.dirname(path), unquote(uri)), "wb") as fh:
                fh.write(data)
        if external_buffer:
            with open(os.path.join(os.path.dirname(path), external_buffer), "wb") as fh:
                fh.write(bytes(self.bin))
            doc = dict(self.doc, buffers=[{"byteLength": len(self.bin),
                                           "uri": external_buffer}])
            with open(path, "w") as fh:
                json.dump(doc, fh)
        elif path.endswith(".glb"):
            doc = dict(self.doc, buffers=[{"byteLength": len(self.bin)}])
            js = json.dumps(doc).encode()
            js += b" " * (-len(js) % 4)
            bn = bytes(self.bin) + b"\0" * (-len(self.bin) % 4)
            out = (struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(bn))
                   + struct.pack("<II", len(js), 0x4E4F534A) + js
                   + struct.pack("<II", len(bn), 0x004E4942) + bn)
            with open(path, "wb") as fh:
                fh.write(out)
        else:
            uri = "data:application/octet-stream;base64," + base64.b64encode(
                bytes(self.bin)).decode()
            doc = dict(self.doc, buffers=[{"byteLength": len(self.bin), "uri": uri}])
            with open(path, "w") as fh:
                json.dump(doc, fh)
        return path


TRIANGLE = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def rotation_z(angle):
    """``(x, y, z, w)`` quaternion of a rotation by ``angle`` about z."""
    return np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])


def matrix_of(t=(0, 0, 0), angle_z=0.0, s=(1, 1, 1)):
    """``T R_z S`` as a 4x4 matrix, built from the angle (not from a quaternion)."""
    c, n = np.cos(angle_z), np.sin(angle_z)
    m = np.eye(4)
    m[:3, :3] = np.array([[c, -n, 0], [n, c, 0], [0, 0, 1]]) @ np.diag(s)
    m[:3, 3] = t
    return m


def apply(m, points):
    p = np.c_[np.asarray(points, np.float64), np.ones(len(points))]
    return (p @ np.asarray(m).T)[:, :3]
