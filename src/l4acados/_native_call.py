"""A C caller for acados' custom update, compiled once per machine (no Cython wrapper).

The controllers drive their OCP solver through the C exchange (:mod:`l4acados._exchange`),
compiled into the solver library as acados' custom update
``int <name>_acados_custom_update(void *capsule, double *data, int len)``. With acados'
ctypes interface, calling it through :mod:`ctypes` costs ~2 µs more per solver phase than the
Cython interface's call (libffi; measured under load, ~4 % of an SQP-RTI iteration at
N = 25), so the call goes through this small CPython extension instead: a ``Caller`` type
that holds the function address, the capsule and a buffer (and a reference to it), and whose
call runs the C function with the GIL held, as Cython's ``custom_update`` does. The same
extension has :func:`check_pack`: the single controller's check of a residual evaluation
(type, dtype, shapes, C order, finiteness) and its packing into the stage parameters in one
call, where numpy needs about ten.

The extension is built at the first use into ``<cache>/native/<hash>/`` (hash of the source,
compiler, flags, Python headers and extension suffix; file lock, atomic rename; never cwd or
site-packages). No compiler, no Python headers, a failed build or
``L4ACADOS_NATIVE_CALL=0``: :func:`caller_type` (and :func:`check_pack`) return ``None``
(logged once) and the callers use :mod:`ctypes` (and numpy).
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["SOURCE", "caller_type", "check_pack", "compile_once", "compiler"]

_log = logging.getLogger(__name__)

SOURCE = r"""
/* l4acados: call int f(void *capsule, double *data, int len) with prebuilt arguments. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>

typedef int (*l4a_fn)(void *, double *, int);

typedef struct {
    PyObject_HEAD
    l4a_fn fn;
    void *capsule;
    double *data;
    int len;
    PyObject *owner; /* keeps the buffer alive */
} Caller;

static PyObject *Caller_call(PyObject *self, PyObject *args, PyObject *kwargs)
{
    Caller *c = (Caller *) self;
    if ((args && PyTuple_GET_SIZE(args)) || (kwargs && PyDict_GET_SIZE(kwargs))) {
        PyErr_SetString(PyExc_TypeError, "Caller() takes no arguments");
        return NULL;
    }
    return PyLong_FromLong((long) c->fn(c->capsule, c->data, c->len));
}

static int Caller_init(PyObject *self, PyObject *args, PyObject *kwargs)
{
    Caller *c = (Caller *) self;
    unsigned long long fn, capsule, data;
    int len;
    PyObject *owner;
    if (!PyArg_ParseTuple(args, "KKKiO", &fn, &capsule, &data, &len, &owner))
        return -1;
    if (!fn || !capsule || !data || len < 0) {
        PyErr_SetString(PyExc_ValueError, "Caller: null address or negative length");
        return -1;
    }
    c->fn = (l4a_fn) (uintptr_t) fn;
    c->capsule = (void *) (uintptr_t) capsule;
    c->data = (double *) (uintptr_t) data;
    c->len = len;
    Py_INCREF(owner);
    Py_XSETREF(c->owner, owner);
    return 0;
}

static void Caller_dealloc(PyObject *self)
{
    Py_XDECREF(((Caller *) self)->owner);
    Py_TYPE(self)->tp_free(self);
}

static PyTypeObject CallerType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "l4a_native_call.Caller",
    .tp_basicsize = sizeof(Caller),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Caller(fn, capsule, data, len, owner)(): fn(capsule, data, len)",
    .tp_new = PyType_GenericNew,
    .tp_init = Caller_init,
    .tp_dealloc = Caller_dealloc,
    .tp_call = Caller_call,
};

/* 1 if some of the n doubles at p is NaN or infinite (all exponent bits set) */
static int nonfinite(const double *p, Py_ssize_t n)
{
    for (Py_ssize_t j = 0; j < n; j++) {
        unsigned long long bits;
        memcpy(&bits, p + j, 8);
        if ((bits & 0x7ff0000000000000ULL) == 0x7ff0000000000000ULL)
            return 1;
    }
    return 0;
}

/* a's C-contiguous buffer of native doubles of shape (d0, d1[, d2]) (d2 < 0: 2-D) into
   *v; 1 on success, 0 (nothing held, no error set) otherwise; -1 on an error. With
   ndarray/f64 given: a must be exactly an ndarray with exactly that dtype object. */
static int f64_view(PyObject *a, PyObject *ndarray, PyObject *f64, Py_ssize_t d0,
                    Py_ssize_t d1, Py_ssize_t d2, int writable, Py_buffer *v)
{
    if (ndarray != NULL) {
        if ((PyObject *) Py_TYPE(a) != ndarray)
            return 0;
        PyObject *dt = PyObject_GetAttrString(a, "dtype");
        if (dt == NULL)
            return -1;
        int same = dt == f64;
        Py_DECREF(dt);
        if (!same)
            return 0;
    }
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(a, v, flags) < 0) {
        PyErr_Clear();
        return 0;
    }
    int nd = d2 < 0 ? 2 : 3;
    int ok = v->itemsize == 8 && v->format != NULL && v->format[0] == 'd' && !v->format[1]
             && v->ndim == nd && v->shape[0] == d0 && v->shape[1] == d1
             && (nd == 2 || v->shape[2] == d2);
    if (!ok)
        PyBuffer_Release(v);
    return ok;
}

/* check_pack(ev, types, Z, P, layout) -> bool: the lean path's check and packing of one
   dynamics residual evaluation (l4acados.controllers.engine).
   types = (ResidualEvaluation, numpy.ndarray, numpy.dtype(float64)),
   layout = (N, ng, nz, np_total, offset of g, offset of G, offset of zhat).
   True: ev is a ResidualEvaluation whose value is exactly an ndarray of that dtype,
   C-contiguous, (N, ng), finite, and whose jacobian is None or the same with (N, ng, nz);
   then for every stage k < N: P[k, g] = value[k], P[k, G] = jacobian[k] (row-major; 0
   without one), P[k, zhat] = Z[k], with P (>= N, np_total) and Z (N, nz) C-contiguous
   float64. False: something is not plainly right, and nothing was written. */
static PyObject *check_pack(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void) self;
    Py_ssize_t L[7];
    if (nargs != 5 || !PyTuple_Check(args[1]) || PyTuple_GET_SIZE(args[1]) != 3
        || !PyTuple_Check(args[4]) || PyTuple_GET_SIZE(args[4]) != 7) {
        PyErr_SetString(PyExc_TypeError,
                        "check_pack(ev, (cls, ndarray, float64), Z, P, layout of 7 ints)");
        return NULL;
    }
    for (int i = 0; i < 7; i++) {
        L[i] = PyLong_AsSsize_t(PyTuple_GET_ITEM(args[4], i));
        if (L[i] == -1 && PyErr_Occurred())
            return NULL;
    }
    const Py_ssize_t N = L[0], ng = L[1], nz = L[2], np_ = L[3];
    PyObject *cls = PyTuple_GET_ITEM(args[1], 0), *nd = PyTuple_GET_ITEM(args[1], 1),
             *f64 = PyTuple_GET_ITEM(args[1], 2);
    int isinst = PyObject_IsInstance(args[0], cls);
    if (isinst <= 0)
        return isinst < 0 ? NULL : Py_NewRef(Py_False);
    PyObject *val = PyObject_GetAttrString(args[0], "value");
    if (val == NULL)
        return NULL;
    PyObject *jac = PyObject_GetAttrString(args[0], "jacobian");
    if (jac == NULL) {
        Py_DECREF(val);
        return NULL;
    }
    Py_buffer bv, bj, bz, bp;
    int have_v = 0, have_j = 0, have_z = 0, have_p = 0, ok = 0, r;
    PyObject *result = NULL;
    if ((r = f64_view(val, nd, f64, N, ng, -1, 0, &bv)) <= 0)
        goto done;
    have_v = 1;
    if (jac != Py_None) {
        if ((r = f64_view(jac, nd, f64, N, ng, nz, 0, &bj)) <= 0)
            goto done;
        have_j = 1;
    }
    if ((r = f64_view(args[2], NULL, NULL, N, nz, -1, 0, &bz)) <= 0)
        goto done;
    have_z = 1;
    if (PyObject_GetBuffer(args[3], &bp, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyErr_Clear();
        r = 0;
        goto done;
    }
    have_p = 1;
    r = 1;
    if (bp.itemsize != 8 || bp.format == NULL || bp.format[0] != 'd' || bp.format[1]
        || bp.len < (Py_ssize_t) sizeof(double) * N * np_ || L[4] < 0 || L[5] < 0 || L[6] < 0
        || L[4] + ng > np_ || L[5] + ng * nz > np_ || L[6] + nz > np_)
        goto done;
    const double *v = (const double *) bv.buf, *z = (const double *) bz.buf;
    const double *J = have_j ? (const double *) bj.buf : NULL;
    if (nonfinite(v, N * ng) || (J != NULL && nonfinite(J, N * ng * nz)))
        goto done;
    double *P = (double *) bp.buf;
    for (Py_ssize_t k = 0; k < N; k++) {
        double *row = P + k * np_;
        memcpy(row + L[4], v + k * ng, sizeof(double) * ng);
        if (J != NULL)
            memcpy(row + L[5], J + k * ng * nz, sizeof(double) * ng * nz);
        else
            memset(row + L[5], 0, sizeof(double) * ng * nz);
        memcpy(row + L[6], z + k * nz, sizeof(double) * nz);
    }
    ok = 1;
done:
    if (have_v) PyBuffer_Release(&bv);
    if (have_j) PyBuffer_Release(&bj);
    if (have_z) PyBuffer_Release(&bz);
    if (have_p) PyBuffer_Release(&bp);
    Py_DECREF(val);
    Py_DECREF(jac);
    if (r < 0)
        return NULL;
    result = ok ? Py_True : Py_False;
    return Py_NewRef(result);
}

static PyMethodDef methods[] = {
    {"check_pack", (PyCFunction) (void (*)(void)) check_pack, METH_FASTCALL,
     "check_pack(ev, types, Z, P, layout) -> bool: check a residual evaluation, pack it"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "l4a_native_call", NULL, -1, methods};

PyMODINIT_FUNC PyInit_l4a_native_call(void)
{
    if (PyType_Ready(&CallerType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&CallerType);
    if (PyModule_AddObject(m, "Caller", (PyObject *) &CallerType) < 0) {
        Py_DECREF(&CallerType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
"""

_FLAGS = ["-O2", "-fPIC", "-shared"]
_MODULE = "l4a_native_call"
_state: dict[str, Any] = {}


def compiler() -> str | None:
    """The C compiler: ``$CC``, Python's ``CC``, else ``cc`` or ``gcc`` on the path."""
    cc = os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc"
    exe = shutil.which(cc.split()[0]) if cc.split() else None
    return exe or shutil.which("cc") or shutil.which("gcc")


def compile_once(source: str, filename: str, cc: str, args: list[str],
                 libs: Sequence[str] = ()) -> Path:
    """``source`` compiled by ``cc *args -o <filename> <source> *libs`` into
    ``<cache>/native/<hash>/<filename>``, once per machine: the hash covers the source,
    compiler, arguments, libraries and platform; a file lock serializes processes, the
    library appears by an atomic rename only when complete. Raises ``OSError`` when the
    compiler fails."""
    from l4acados._acados import cache_root

    key = hashlib.sha256("\0".join([source, cc, *args, *libs, platform.machine(),
                                    sys.platform]).encode()).hexdigest()[:16]
    directory = cache_root() / "native" / key
    lib = directory / filename
    if lib.exists():
        return lib
    directory.mkdir(parents=True, exist_ok=True)
    import filelock

    with filelock.FileLock(str(directory) + ".lock"):
        if lib.exists():
            return lib
        src = directory / (filename.split(".", 1)[0] + ".c")
        src.write_text(source)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=directory)
        os.close(fd)
        try:
            proc = subprocess.run([cc, *args, "-o", tmp, str(src), *libs], cwd=directory,
                                  capture_output=True, text=True, timeout=120)
            if proc.returncode != 0:
                raise OSError(f"{cc} failed: {proc.stderr.strip()[:500]}")
            os.replace(tmp, lib)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    return lib


def check_pack() -> Any:
    """The compiled ``check_pack(ev, types, Z, P, layout) -> bool`` of the single
    controller's lean path (the check of a dynamics residual evaluation and its packing into
    the stage parameters in one call; the C source's comment says what it checks and
    writes, the engine's ``_lean_preparation`` how it is used),
    or ``None`` where the extension is unavailable (as :func:`caller_type`)."""
    return None if caller_type() is None else _state["check_pack"]


def caller_type() -> type | None:
    """The ``Caller`` type (built at the first call), or ``None`` (logged once): no
    compiler, no ``Python.h``, a failed build, or ``L4ACADOS_NATIVE_CALL=0``."""
    if os.environ.get("L4ACADOS_NATIVE_CALL", "1") == "0":
        return None
    if "type" in _state:
        return _state["type"]
    result = None
    try:
        cc = compiler()
        include = sysconfig.get_paths().get("include") or ""
        suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
        if cc is None:
            raise OSError("no C compiler found")
        if not (Path(include) / "Python.h").is_file():
            raise OSError(f"no Python.h in {include!r}")
        path = compile_once(SOURCE, _MODULE + suffix, cc, [*_FLAGS, f"-I{include}"])
        spec = importlib.util.spec_from_file_location(_MODULE, path)
        if spec is None or spec.loader is None:
            raise ImportError(f"cannot load {path}")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        result = module.Caller
        _state["check_pack"] = module.check_pack
    except Exception as exc:  # any failure: the ctypes call instead
        _log.info("exchange calls through ctypes (the native caller is unavailable: %s: %s)",
                  type(exc).__name__, exc)
    _state["type"] = result
    return result
