"""An independent evaluation of CAD faces by OpenCascade (PyPI
cadquery-ocp-novtk), for tests/cad_ocp.rs.

For every face of the STEP file given, the nodes of OpenCascade's own
triangulation of the trimmed face (so they lie on the face, inside its
edges) at their (u, v), with OpenCascade's point and unit normal there (the
face's orientation applied: reversed faces flipped). One JSON object per
line: {"kind": "plane", "p": [x, y, z], "n": [nx, ny, nz]}. Exit 3 when OCP
is not installed.
"""
import json
import sys

try:
    from OCP.BRep import BRep_Tool
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.GeomAbs import GeomAbs_SurfaceType as T
    from OCP.gp import gp_Pnt, gp_Vec
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_FACE, TopAbs_REVERSED
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopoDS import TopoDS
except ImportError as e:
    print(f"OCP is not installed: {e}", file=sys.stderr)
    sys.exit(3)

KINDS = {
    T.GeomAbs_Plane: "plane",
    T.GeomAbs_Cylinder: "cylinder",
    T.GeomAbs_Cone: "cone",
    T.GeomAbs_Sphere: "sphere",
    T.GeomAbs_BSplineSurface: "bspline",
    T.GeomAbs_Torus: "torus",
}


def main(path, per_face):
    reader = STEPControl_Reader()
    if reader.ReadFile(path) != 1:
        print(f"OCP cannot read {path}", file=sys.stderr)
        return 1
    reader.TransferRoots()
    shape = reader.OneShape()
    BRepMesh_IncrementalMesh(shape, 0.2, False, 0.3, True)
    explorer = TopExp_Explorer(shape, TopAbs_FACE)
    while explorer.More():
        face = TopoDS.Face(explorer.Current())
        explorer.Next()
        surface = BRepAdaptor_Surface(face)
        kind = KINDS.get(surface.GetType(), "other")
        loc = TopLoc_Location()
        tri = BRep_Tool.Triangulation_s(face, loc)
        if tri is None or not tri.HasUVNodes():
            continue
        flip = face.Orientation() == TopAbs_REVERSED
        n = tri.NbNodes()
        step = max(1, n // per_face)
        for i in range(1, n + 1, step):
            uv = tri.UVNode(i)
            p, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
            surface.D1(uv.X(), uv.Y(), p, du, dv)
            normal = du.Crossed(dv)
            if normal.Magnitude() < 1e-12:
                continue
            normal.Normalize()
            if flip:
                normal.Reverse()
            print(json.dumps({
                "kind": kind,
                "p": [p.X(), p.Y(), p.Z()],
                "n": [normal.X(), normal.Y(), normal.Z()],
            }))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 12))
