"""A C caller for acados' custom update, compiled once per machine (no Cython wrapper).

The controllers drive their OCP solver through the C exchange (:mod:`l4acados._exchange`),
compiled into the solver library as acados' custom update
``int <name>_acados_custom_update(void *capsule, double *data, int len)``. With acados'
ctypes interface, calling it through :mod:`ctypes` costs ~2 µs more per solver phase than the
Cython interface's call (libffi; measured under load, ~4 % of an SQP-RTI iteration at
N = 25), so the call goes through this small CPython extension instead: a ``Caller`` type
that holds the function address, the capsule and a buffer (and a reference to it), and whose
call runs the C function with the GIL held, as Cython's ``custom_update`` does.

The extension is built at the first use into ``<cache>/native/<hash>/`` (hash of the source,
compiler, flags, Python headers and extension suffix; file lock, atomic rename; never cwd or
site-packages). No compiler, no Python headers, a failed build or
``L4ACADOS_NATIVE_CALL=0``: :func:`caller_type` returns ``None`` (logged once) and the
callers use :mod:`ctypes`.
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

__all__ = ["SOURCE", "caller_type", "compile_once", "compiler", "finite_f64"]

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

/* finite_f64(a, shape_a, b, shape_b, ...): True iff every a (None: skipped) exports a
   C-contiguous buffer of native doubles ("d") of exactly that shape (a tuple of ints) and
   every entry is finite (a bit test: all exponent bits set is NaN or inf); else False. */
static PyObject *finite_f64(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void) self;
    if (nargs % 2) {
        PyErr_SetString(PyExc_TypeError, "finite_f64: expected (array, shape) pairs");
        return NULL;
    }
    for (Py_ssize_t i = 0; i < nargs; i += 2) {
        PyObject *a = args[i], *shape = args[i + 1];
        if (a == Py_None)
            continue;
        if (!PyTuple_Check(shape)) {
            PyErr_SetString(PyExc_TypeError, "finite_f64: a shape must be a tuple");
            return NULL;
        }
        Py_buffer v;
        if (PyObject_GetBuffer(a, &v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
            PyErr_Clear();
            Py_RETURN_FALSE;
        }
        int ok = v.itemsize == 8 && v.format != NULL && v.format[0] == 'd' && !v.format[1]
                 && v.ndim == PyTuple_GET_SIZE(shape);
        for (int d = 0; ok && d < v.ndim; d++) {
            Py_ssize_t n = PyLong_AsSsize_t(PyTuple_GET_ITEM(shape, d));
            if (n == -1 && PyErr_Occurred()) {
                PyBuffer_Release(&v);
                return NULL;
            }
            ok = v.shape[d] == n;
        }
        const unsigned char *p = (const unsigned char *) v.buf;
        Py_ssize_t count = ok ? v.len / 8 : 0;
        for (Py_ssize_t j = 0; j < count; j++) {
            unsigned long long bits;
            memcpy(&bits, p + 8 * j, 8);
            if ((bits & 0x7ff0000000000000ULL) == 0x7ff0000000000000ULL) {
                ok = 0;
                break;
            }
        }
        PyBuffer_Release(&v);
        if (!ok)
            Py_RETURN_FALSE;
    }
    Py_RETURN_TRUE;
}

static PyMethodDef methods[] = {
    {"finite_f64", (PyCFunction) (void (*)(void)) finite_f64, METH_FASTCALL,
     "finite_f64(a, shape_a, ...): C-contiguous float64 arrays of those shapes, all finite"},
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


def finite_f64() -> Any:
    """The compiled ``finite_f64(a, shape_a, b, shape_b, ...) -> bool`` (``True`` iff each
    ``a`` that is not ``None`` is a C-contiguous native float64 buffer of exactly
    ``shape_a`` with every entry finite), or ``None`` where the extension is unavailable
    (as :func:`caller_type`)."""
    return None if caller_type() is None else _state["finite_f64"]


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
        _state["finite_f64"] = module.finite_f64
    except Exception as exc:  # any failure: the ctypes call instead
        _log.info("exchange calls through ctypes (the native caller is unavailable: %s: %s)",
                  type(exc).__name__, exc)
    _state["type"] = result
    return result
