"""Reads a PLY file with plyfile, a reader depthkit did not write, for the CLI tests.

Usage: read_ply.py FILE.ply VERTICES.npy
Writes the vertices as a float64 [N, 6] array (x, y, z, red, green, blue) to VERTICES.npy and
prints the header as plyfile sees it, as JSON, on stdout.
"""

import json
import sys

import numpy as np
from plyfile import PlyData


def main() -> None:
    ply = PlyData.read(sys.argv[1])
    vertex = ply["vertex"]
    names = ["x", "y", "z", "red", "green", "blue"]
    columns = [np.asarray(vertex[n], dtype=np.float64) for n in names]
    np.save(sys.argv[2], np.stack(columns, axis=1) if len(vertex.data) else np.zeros((0, 6)))
    header = {
        "text": bool(ply.text),
        "byte_order": ply.byte_order,
        "comments": list(ply.comments),
        "elements": [e.name for e in ply.elements],
        "count": int(vertex.count),
        "properties": [[p.name, str(p.val_dtype)] for p in vertex.properties],
    }
    print(json.dumps(header))


if __name__ == "__main__":
    main()
