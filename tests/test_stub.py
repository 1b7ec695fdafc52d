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


def _stub_functions() -> dict[str, ast.FunctionDef]:
    """Qualified name ("Recorder.record_tick", "capsule_distances") -> its stub definition."""
    tree = ast.parse(STUB.read_text(encoding="utf-8"))
    out: dict[str, ast.FunctionDef] = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            out[node.name] = node
        elif isinstance(node, ast.ClassDef):
            for member in node.body:
                if isinstance(member, ast.FunctionDef):
                    out[f"{node.name}.{member.name}"] = member
    return out


def _stub_parameters(fn: ast.FunctionDef) -> list[tuple[str, object]]:
    """(name, default or inspect.Parameter.empty) of the stub's parameters, self/cls left out."""
    args = [*fn.args.posonlyargs, *fn.args.args]
    defaults = [inspect.Parameter.empty] * (len(args) - len(fn.args.defaults)) + [
        ast.literal_eval(d) for d in fn.args.defaults]
    params = [(a.arg, d) for a, d in zip(args, defaults)]
    params += [(a.arg, inspect.Parameter.empty if d is None else ast.literal_eval(d))
               for a, d in zip(fn.args.kwonlyargs, fn.args.kw_defaults)]
    return [p for p in params if p[0] not in ("self", "cls")]


def _runtime_parameters(obj: object) -> list[tuple[str, object]]:
    return [(p.name, p.default) for p in inspect.signature(obj).parameters.values() if p.name not in ("self", "cls")]


def test_stub_signatures_match_the_modules() -> None:
    """Every function and method of the stub takes the parameters, in order and with the defaults, that
    the native module declares (pyo3's text signatures), and properties are properties: a stub that
    drifts from the code fails here, not in a user's type checker."""
    checked = 0
    for qualname, fn in _stub_functions().items():
        owner_name, _, member = qualname.rpartition(".")
        owner = getattr(_native, owner_name) if owner_name else _native
        name = member or qualname
        decorators = {d.id for d in fn.decorator_list if isinstance(d, ast.Name)}
        if "property" in decorators:
            assert inspect.isdatadescriptor(vars(owner)[name]), f"{qualname} is not a property at runtime"
            continue
        if name.startswith("__") and name != "__init__":
            continue  # protocol methods (__enter__, __exit__, ...): their signatures are the protocol's
        runtime = owner if name == "__init__" else getattr(owner, name)
        assert _stub_parameters(fn) == _runtime_parameters(runtime), qualname
        checked += 1
    assert checked > 20  # the whole API, not a few names
