"""CasADi Functions compiled to C, cached on disk; shared by the plant and the filter.

A Function is turned into C by CasADi's code generator, compiled once with the system C compiler
(`cc -O1`) and loaded with `casadi.external`. The shared library is cached under a name that is the
SHA-256 of the Function's serialized graph, the flags and CasADi's version, so the key changes
whenever the model, the configuration baked into a kernel or CasADi changes; the C is generated only
on a miss. The directory is $GLYCO_GUARD_KERNEL_CACHE, else ~/.cache/glyco_guard/filter_kernels (a
temporary directory if that is not writable). A Function that cannot be compiled, or whose compiled
output differs from the CasADi virtual machine's at a test point, is returned uncompiled.

Why in the model layer: the simulator (perfusion_sim) and the filter (safety_filter_node) compile
the model's Functions the same way, and neither may import the other.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings

import casadi as ca
import numpy as np

JIT_FLAGS = ("-O1",)


def cache_dir() -> str:
    d = os.environ.get("GLYCO_GUARD_KERNEL_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "glyco_guard", "filter_kernels")
    try:
        os.makedirs(d, exist_ok=True)
        if os.access(d, os.W_OK):
            return d
    except OSError:
        pass
    d = os.path.join(tempfile.gettempdir(), "glyco_guard_filter_kernels")
    os.makedirs(d, exist_ok=True)
    return d


def _source(fn: ca.Function, reverse: bool) -> str:
    cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    cg.add(fn)
    if reverse:
        cg.add(fn.reverse(1))
    return cg.dump()


def _key(fn: ca.Function, reverse: bool) -> str:
    """The library's name: a hash of the Function's serialized graph (what determines the C; ~6x
    cheaper than generating the C just to name it), the derivative wanted, the flags and CasADi's
    version (its code generator)."""
    blob = fn.serialize() + f"\0{reverse}\0{' '.join(JIT_FLAGS)}\0{ca.__version__}"
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def compile_functions(jobs: list) -> list:
    """jobs: (fn, test_args, reverse). Returns [(Function, compiled?)] in the same order.

    Missing libraries are compiled in parallel (one `cc` process each). reverse: also compile the
    first-order reverse derivative (`adj1_<name>`, which casadi.external picks up), so the external
    can sit in an NLP graph that CasADi differentiates once per solve for the multipliers. A kernel
    that fails (no compiler, unwritable cache, output differs from the VM's) is returned as is."""
    d = cache_dir()
    plans = []
    for fn, args, reverse in jobs:
        try:
            lib = os.path.join(d, f"{fn.name()}_{_key(fn, reverse)}.so")
            proc = tmp = None
            if not os.path.exists(lib):
                src = _source(fn, reverse)
                tmp = tempfile.mkdtemp(dir=d)
                c_file = os.path.join(tmp, f"{fn.name()}.c")
                with open(c_file, "w") as fh:
                    fh.write(src)
                proc = subprocess.Popen(["cc", *JIT_FLAGS, "-fPIC", "-shared", "-o",
                                         os.path.join(tmp, "lib.so"), c_file, "-lm"],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            plans.append((lib, proc, tmp, None))
        except Exception as exc:
            plans.append((None, None, None, exc))
    out = []
    for (fn, args, _), (lib, proc, tmp, err) in zip(jobs, plans):
        try:
            if err is not None:
                raise err
            if proc is not None:
                _, stderr = proc.communicate(timeout=900)
                if proc.returncode:
                    raise RuntimeError(f"cc failed: {stderr.decode(errors='replace')[-300:]}")
                os.replace(os.path.join(tmp, "lib.so"), lib)   # atomic for concurrent builders
            ext = ca.external(fn.name(), lib)
            for r, g in zip(fn.call(args), ext.call(args)):
                r, g = np.array(r), np.array(g)
                if r.shape != g.shape or not np.allclose(r, g, rtol=1e-12, atol=1e-14):
                    raise RuntimeError("compiled output differs from the CasADi VM")
            out.append((ext, True))
        except Exception as exc:
            warnings.warn(f"kernel {fn.name()} not compiled ({exc}); using the "
                          "CasADi VM", RuntimeWarning, stacklevel=2)
            out.append((fn, False))
        finally:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
    return out
