"""Code identity of a task: normalised ASTs of its module and every first-party module it imports.

Comments, docstrings and formatting do not count (a reformat keeps every key); a changed
helper or constant anywhere in the import closure does (a new key, so a recompute).
First-party means a module whose source file lies outside the standard library and the
installed site-packages: the project itself, and test modules.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import os
import site
import sys
import sysconfig
from collections.abc import Callable
from functools import lru_cache

from store.hashing import hash_struct


@lru_cache(maxsize=1)
def _third_party_roots() -> tuple[str, ...]:
    paths = {sysconfig.get_paths()[k] for k in ("stdlib", "platstdlib", "purelib", "platlib")}
    paths.update(site.getsitepackages())
    paths.add(site.getusersitepackages())
    paths.update({sys.base_prefix, sys.prefix} if sys.prefix != sys.base_prefix else set())
    return tuple(sorted(os.path.realpath(p) + os.sep for p in paths if p))


def _first_party_file(module: str) -> str | None:
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError, AttributeError):
        return None
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        return None
    origin = os.path.realpath(spec.origin)
    if any(origin.startswith(root) for root in _third_party_roots()):
        return None
    return origin


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


@lru_cache(maxsize=4096)
def _file_info(path: str, mtime_ns: int, size: int) -> tuple[str, tuple[tuple[str, tuple[str, ...], int], ...]]:
    """(normalised-AST hash, imports) of one source file; cached by path, mtime and size."""
    with open(path, "rb") as f:
        source = f.read()
    tree = _strip_docstrings(ast.parse(source, filename=path))
    digest = hashlib.sha256(ast.dump(tree, annotate_fields=False, include_attributes=False).encode()).hexdigest()
    imports: list[tuple[str, tuple[str, ...], int]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imports.extend((alias.name, (), 0) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            imports.append((node.module or "", tuple(a.name for a in node.names), node.level))
    return digest, tuple(imports)


def _package_of(module: str, path: str) -> str:
    return module if os.path.basename(path) == "__init__.py" else module.rpartition(".")[0]


def _resolve(module: str, path: str, target: str, names: tuple[str, ...], level: int) -> list[str]:
    if level:
        base = _package_of(module, path).split(".")
        base = base[: len(base) - (level - 1)] if level > 1 else base
        target = ".".join([*base, target] if target else base)
    out = [target] if target else []
    for n in names:
        if n != "*":
            out.append(f"{target}.{n}")
    return out


_closures: dict[str, tuple[tuple[tuple[str, int, int], ...], dict[str, str]]] = {}


def _stats(paths: list[str]) -> tuple[tuple[str, int, int], ...]:
    out = []
    for p in paths:
        try:
            st = os.stat(p)
            out.append((p, st.st_mtime_ns, st.st_size))
        except OSError:
            out.append((p, -1, -1))
    return tuple(out)


def module_closure(module: str) -> dict[str, str]:
    """`{module: normalised-source hash}` for `module` and its first-party import closure.

    Cached per process; the cache is checked against the files' sizes and times on every
    call, so an edited file is seen at once (a long-lived worker included).
    """
    cached = _closures.get(module)
    if cached is not None and _stats([p for p, _, _ in cached[0]]) == cached[0]:
        return dict(cached[1])
    closure, paths = _walk(module)
    _closures[module] = (_stats(paths), closure)
    return dict(closure)


def _walk(module: str) -> tuple[dict[str, str], list[str]]:
    seen: dict[str, str] = {}
    paths: list[str] = []
    todo = [module]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        path = _first_party_file(mod)
        if path is None:
            if mod == module:
                raise ValueError(f"module {module!r} has no first-party Python source to hash")
            continue
        st = os.stat(path)
        digest, imports = _file_info(path, st.st_mtime_ns, st.st_size)
        seen[mod] = digest
        paths.append(path)
        for target, names, level in imports:
            for cand in _resolve(mod, path, target, names, level):
                if cand not in seen:
                    todo.append(cand)
        # a submodule's package __init__ runs first, so it is part of the code too
        parent = mod.rpartition(".")[0]
        if parent and parent not in seen:
            todo.append(parent)
    return dict(sorted(seen.items())), paths


def clear_caches() -> None:
    """Forget every cached hash (tests that rewrite modules within one clock tick use this)."""
    _closures.clear()
    _file_info.cache_clear()


def qualified_name(fn: Callable[..., object]) -> str:
    mod = getattr(fn, "__module__", None)
    qual = getattr(fn, "__qualname__", None)
    if not mod or not qual or "<" in qual or mod == "__main__":
        raise ValueError(
            f"a task must be a module-level function in an importable module, got {fn!r} "
            f"(module {mod!r}, qualname {qual!r})"
        )
    return f"{mod}:{qual}"


def code_digest(closure: dict[str, str]) -> str:
    return hash_struct("code", closure)
