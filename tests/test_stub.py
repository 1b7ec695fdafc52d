"""The typed stub python/nscbf/_native.pyi says what the native module really has: every class,
function, method and property in the stub exists at runtime, and every public runtime name is in the
stub (so neither can drift from the other)."""

import ast
import inspect

from nscbf import _native

from conftest import REPO

STUB = REPO / "python" / "nscbf" / "_native.pyi"


def stub_names() -> dict[str, set[str] | None]:
    """Top-level name -> member names (classes) or None (functions, constants)."""
    tree = ast.parse(STUB.read_text(encoding="utf-8"))
    out: dict[str, set[str] | None] = {}
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            out[node.name] = {n.name for n in node.body if isinstance(n, ast.FunctionDef)}
        elif isinstance(node, ast.FunctionDef):
            out[node.name] = None
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id != "F64":
            out[node.target.id] = None
    return out


def test_every_stub_name_exists_at_runtime() -> None:
    for name, members in stub_names().items():
        assert hasattr(_native, name), f"stub declares {name}, the module has none"
        for m in members or ():
            assert hasattr(getattr(_native, name), m), f"stub declares {name}.{m}, the class has none"


def test_every_public_runtime_name_is_in_the_stub() -> None:
    stub = stub_names()
    for name, obj in vars(_native).items():
        if name.startswith("_") and name != "__version__":
            continue
        assert name in stub, f"_native.{name} is missing from the stub"
        if inspect.isclass(obj) and not issubclass(obj, BaseException):
            public = {m for m in vars(obj) if not m.startswith("_") or m in ("__init__", "__enter__", "__exit__")}
            public -= {"__init__"} if "__init__" not in vars(obj) else set()
            missing = {m for m in public if m not in (stub[name] or set())} - {"__new__"}
            assert not missing, f"{name}: {sorted(missing)} missing from the stub"
