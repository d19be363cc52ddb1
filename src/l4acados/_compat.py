"""Every difference between the acados versions l4acados runs on, in one place.

Two generations of acados' Python interface are supported (PyPI build: acados < 0.4;
source: acados >= 0.4, 0.6.0 tested):

- horizon: ``ocp.dims.N`` | ``ocp.solver_options.N_horizon``;
- names of generated code and C symbols: ``model.name`` | ``ocp.name`` / ``sim.name``;
- code export dir, json file, acados paths: attributes of the OCP/sim |
  ``obj.code_gen_options``;
- code generation: ``generate(obj, json_file=...)`` | ``generate(obj)``;
- dims made consistent: ``make_ocp_dims_consistent`` | ``obj.make_consistent()``;
- JSON view of the problem: ``format_class_dict`` + layout | ``obj.to_dict()``;
- ctypes solver from a built folder: ``json_file=`` argument | ``code_gen_options.json_file``;
- ``zoro_description``: plain attribute | property (acados then renders its own zoRO code);
- C: ``ocp_nlp_constraints_model_set(config, dims, in, k, ...)`` |
  ``(config, dims, in, out, k, ...)``; ``ocp_nlp_get(config, solver, ...)`` |
  ``(solver, ...)``;
- batch solver: absent | ``AcadosOcpBatchSolver`` (OpenMP);
- when the NLP's bounds enter the QP: in the preparation phase (``rti_phase 1``; the
  constraint modules have no ``update_qp_vectors``) | in the feedback phase
  (:func:`qp_bounds_set_in_preparation`);
- the SQP-RTI statistics (QP status and iterations of the last QP): both keep them in the
  solver memory's ``stat`` table, read in place through ``ocp_nlp_get(..., "stat")``
  (:func:`rti_stat_view`).

Which generation is present is *detected* (attributes of ``acados_template``, signatures in
the installed C headers), never read from a version number: the ``acados_template`` of
0.6.0 still calls itself 0.5.1. Nothing else in l4acados asks which acados it talks to;
controllers, the build cache, the C exchange and the zero-order GP-MPC template call the
functions here.
"""

from __future__ import annotations

import copy
import functools
import re
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np

from l4acados._acados import acados, acados_template, quiet

__all__ = [
    "C_COMPAT_HEADER", "c_compat_header", "generate", "has_batch_solver", "has_solver_option",
    "horizon", "load_batch_solver", "load_cython_solver", "load_ctypes_solver",
    "custom_update_symbol", "fast_custom_update", "install_fast_setters", "last_qp_stats",
    "make_consistent", "on_new_memory",
    "set_batch_functionality",
    "problem_description", "qp_bounds_set_in_preparation", "rti_stat_view", "set_acados_paths",
    "set_export_paths", "set_horizon",
    "set_problem_name", "without_zoro_description",
]

Kind = Literal["ocp", "sim"]

#: name of the generated header that maps the C API differences onto ``L4A_*`` macros
C_COMPAT_HEADER = "l4a_acados_compat.h"

_PATH_FIELDS = {"code_export_directory", "json_file", "acados_include_path", "acados_lib_path",
                "cython_include_dirs", "shared_lib_ext", "acados_link_libs", "os"}


@functools.cache
def _has_code_gen_options() -> bool:
    """acados >= 0.4: code generation options live in ``obj.code_gen_options``."""
    at = acados_template()
    with quiet(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return hasattr(at, "AcadosCodeGenOptions") or hasattr(at.AcadosOcp(), "code_gen_options")


# ------------------------------------------------------------------------- the horizon
def horizon(ocp: Any) -> int:
    """The number of shooting intervals ``N`` of ``ocp``, however the user set it.

    ``ocp.solver_options.N_horizon`` (acados >= 0.4) or ``ocp.dims.N`` (before, and
    deprecated since); raises ``ValueError`` when neither is set or they disagree.
    """
    so_N = getattr(ocp.solver_options, "N_horizon", None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        dims_N = getattr(ocp.dims, "N", None)
    if so_N is not None and dims_N is not None and int(so_N) != int(dims_N):
        raise ValueError(f"inconsistent horizon: solver_options.N_horizon = {so_N}, "
                         f"dims.N = {dims_N}: set one of them")
    value = so_N if so_N is not None else dims_N
    if value is None:
        raise ValueError("the OCP has no horizon: set ocp.solver_options.N_horizon (acados "
                         ">= 0.4) or ocp.dims.N")
    return int(value)


def set_horizon(ocp: Any, N: int) -> None:
    """Set the horizon in the attribute(s) this acados reads (on an OCP l4acados owns)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        if _has_code_gen_options():
            ocp.solver_options.N_horizon = int(N)
        else:
            # an OCP written for acados >= 0.4 carries N_horizon as a stray attribute here
            vars(ocp.solver_options).pop("N_horizon", None)
        ocp.dims.N = int(N)


# --------------------------------------------------------------------- code generation
def make_consistent(obj: Any, kind: Kind) -> None:
    """Detect dimensions and check the problem, as acados does before generating code."""
    at = acados_template()
    with quiet(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        if kind == "ocp":
            set_horizon(obj, horizon(obj))
            if hasattr(obj, "make_consistent"):
                obj.make_consistent()
            else:
                at.acados_ocp_solver.make_ocp_dims_consistent(obj)
        elif hasattr(obj, "make_consistent"):
            obj.make_consistent()
        else:
            at.acados_sim_solver.make_sim_dims_consistent(obj)


def _drop_paths(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _drop_paths(v) for k, v in d.items() if k not in _PATH_FIELDS}
    return d


def problem_description(obj: Any, kind: Kind) -> dict[str, Any]:
    """acados' own dict view of an ``AcadosOcp``/``AcadosSim`` (what its JSON dump holds),
    without paths and names that do not change the generated code's maths."""
    at = acados_template()
    with quiet(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        if hasattr(obj, "to_dict"):
            d = obj.to_dict()
            d.pop("name", None)
            d.pop("hash", None)
            return _drop_paths(d)
        if kind == "ocp":
            layout = at.utils.get_ocp_nlp_layout()
        else:
            import json

            layout = json.loads((Path(at.__file__).parent / "acados_sim_layout.json")
                                .read_text())
        d = dict(obj.__dict__)
        for struct, v in layout.items():
            if isinstance(v, dict) and hasattr(obj, struct):
                d[struct] = dict(getattr(obj, struct).__dict__)
        return _drop_paths(at.utils.format_class_dict(d))


def json_default(obj: Any) -> Any:
    """``json.dumps(default=…)`` for what acados' problem descriptions hold."""
    at = acados_template()
    try:
        return at.utils.make_object_json_dumpable(obj)
    except TypeError:
        if hasattr(obj, "__dict__"):
            return dict(vars(obj))
        return repr(obj)


def set_problem_name(obj: Any, name: str) -> None:
    """Name the generated code (headers, libraries, C symbols) ``name``."""
    obj.model.name = name
    if _has_code_gen_options():
        obj.name = name


def set_export_paths(obj: Any, directory: Path, json_file: Path) -> None:
    """Where generated code and the problem's JSON go."""
    if _has_code_gen_options():
        obj.code_gen_options.code_export_directory = str(directory)
        obj.code_gen_options.json_file = str(json_file)
    else:
        obj.code_export_directory = str(directory)
        obj.json_file = str(json_file)


def set_acados_paths(obj: Any) -> None:
    """Point the generated Makefile at the acados in use."""
    inst = acados()
    include, lib = str(inst.root / "include"), str(inst.lib_dir)
    if _has_code_gen_options():
        obj.code_gen_options.acados_include_path = include
        obj.code_gen_options.acados_lib_path = lib
    else:
        obj.acados_include_path = include
        obj.acados_lib_path = lib


def generate(obj: Any, kind: Kind, json_file: Path) -> None:
    """Generate the C code of ``obj`` into its export directory (no compilation)."""
    at = acados_template()
    cls = at.AcadosOcpSolver if kind == "ocp" else at.AcadosSimSolver
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        if _has_code_gen_options():
            cls.generate(obj, verbose=False)
        else:
            cls.generate(obj, json_file=str(json_file))


# ------------------------------------------------------------------- loading solvers
def load_cython_solver(module: Any, obj: Any, kind: Kind, name: str) -> Any:
    """The Cython solver object of a built extension ``module``."""
    if kind == "ocp":
        return module.AcadosOcpSolverCython(name, obj.solver_options.nlp_solver_type,
                                            horizon(obj))
    return module.AcadosSimSolverCython(name)


def solver_ocp(solver: Any) -> Any:
    """The ``AcadosOcp`` a ctypes ``AcadosOcpSolver`` was made from: ``solver.ocp`` since
    acados 0.5.5 (``acados_ocp`` warns there, deprecated), ``solver.acados_ocp`` before."""
    ocp = getattr(type(solver), "ocp", None)
    return solver.ocp if ocp is not None else solver.acados_ocp


def load_ctypes_solver(obj: Any, kind: Kind, json_file: Path) -> Any:
    """The ctypes solver object of ``obj``, built already in its export directory.

    An OCP solver's ``custom_update`` is replaced on the instance by
    :func:`fast_custom_update`, its ``constraints_set``, ``cost_set`` and ``set`` by
    :func:`install_fast_setters` (same calls, same results, without acados' per-call
    setup)."""
    at = acados_template()
    cls = at.AcadosOcpSolver if kind == "ocp" else at.AcadosSimSolver
    with warnings.catch_warnings(), quiet():  # its constructor prints (OpenMP or not)
        warnings.simplefilter("ignore", DeprecationWarning)
        if _has_code_gen_options():
            obj.code_gen_options.json_file = str(json_file)
            solver = cls(obj, build=False, generate=False, verbose=False,
                         check_reuse_possible=False)
        else:
            solver = cls(obj, json_file=str(json_file), build=False, generate=False)
    if kind == "ocp":
        solver.custom_update = fast_custom_update(solver)
        install_fast_setters(solver)
    return solver


def custom_update_symbol(solver: Any) -> Any:
    """The ctypes function ``<name>_acados_custom_update`` of a ctypes ``AcadosOcpSolver``
    (its problem name: ``model_name`` before acados 0.4, ``ocp.name`` since)."""
    name = getattr(solver, "model_name", None)
    if name is None:
        name = solver.ocp.name
    return getattr(solver.shared_lib, f"{name}_acados_custom_update")


def fast_custom_update(solver: Any):
    """``custom_update(data) -> status`` of a ctypes ``AcadosOcpSolver``, as acados' own
    method (``data`` converted to a contiguous float64 array, its address and length
    passed to ``<model_name>_acados_custom_update``) with the C prototype set up once
    instead of on every call (acados' method costs ~10 µs a call, this ~1.5 µs)."""
    import ctypes

    symbol = custom_update_symbol(solver)
    fn = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int)(
        ctypes.cast(symbol, ctypes.c_void_p).value)
    capsule = solver.capsule

    def custom_update(data_: np.ndarray) -> int:
        data = np.ascontiguousarray(data_, dtype=np.float64)
        return fn(capsule, data.ctypes.data, data.shape[0])

    custom_update.__doc__ = type(solver).custom_update.__doc__
    return custom_update


def rti_stat_view(solver: Any) -> tuple[memoryview, int] | None:
    """acados' SQP-RTI statistics table of a ctypes ``AcadosOcpSolver``, in place: a 1-D
    float64 ``memoryview`` ``(stat_m stat_n,)`` of the solver memory's ``stat`` array and
    the index of the last QP's status in it (its iterations at ``index + 1``); ``None`` for
    a solver without ``shared_lib`` (the Cython interface: no pointer to read from).

    After an RTI feedback (one SQP iteration: acados' ``nlp_iter`` is 1) row 1 holds
    ``(qp_status, qp_iter)`` of that QP, what ``get_stats("statistics")[1:3, -1]`` returns
    (the table, row-major ``stat[stat_n·iter + j]``, is the same in both generations). The
    view is valid while the solver's C memory is: acados re-creates it (and the Python
    interface re-reads ``solver.nlp_solver``) in ``update_qp_solver_cond_N``, so callers
    check that ``solver.nlp_solver`` is still the object they built the view with.
    """
    import ctypes

    lib = getattr(solver, "shared_lib", None)
    if lib is None or getattr(solver, "nlp_solver", None) is None:
        return None
    _, get_with_config = _c_signatures()
    head = ((ctypes.c_void_p(solver.nlp_config),) if get_with_config else ()) + (
        ctypes.c_void_p(solver.nlp_solver),)
    m, n, ptr = ctypes.c_int(0), ctypes.c_int(0), ctypes.c_void_p()
    for field, out in ((b"stat_m", m), (b"stat_n", n), (b"stat", ptr)):
        lib.ocp_nlp_get(*head, field, ctypes.byref(out))
    if not ptr.value or m.value < 1 or n.value < 2:
        return None
    table = (ctypes.c_double * (m.value * n.value)).from_address(ptr.value)
    return memoryview(table).cast("B").cast("d"), n.value * (min(m.value, 2) - 1)


class _LastQpStats:
    """``[0]``: qp_status, ``[1]``: qp_iter of the solver's last QP through acados'
    ``get_stats("statistics")`` (the Cython interface, ~5-7 µs a read)."""

    def __init__(self, solver: Any):
        self._solver = solver

    def __getitem__(self, k: int) -> float:
        return float(self._solver.get_stats("statistics")[1 + k, -1])


def last_qp_stats(solver: Any) -> Any:
    """``(qp_status, qp_iter)`` of the solver's last QP as a 2-element float64 numpy view of
    acados' statistics table in place (:func:`rti_stat_view`; valid until acados re-creates
    the memory: :func:`on_new_memory`), or, for the Cython interface, an object indexed the
    same way that reads ``get_stats``."""
    t = rti_stat_view(solver)
    if t is None:
        return _LastQpStats(solver)
    return np.frombuffer(t[0], dtype=np.float64, count=2, offset=8 * t[1])


def on_new_memory(solver: Any, callback: Any) -> None:
    """Call ``callback()`` after acados re-created ``solver``'s C memory: in
    ``update_qp_solver_cond_N``, the only method that does (wrapped on the instance)."""
    orig = getattr(solver, "update_qp_solver_cond_N", None)
    if orig is None:
        return

    @functools.wraps(orig)
    def update_qp_solver_cond_N(*args, **kwargs):
        out = orig(*args, **kwargs)
        callback()
        return out

    solver.update_qp_solver_cond_N = update_qp_solver_cond_N


#: the fields acados' ``AcadosOcpSolver.set`` hands to its constraint and cost modules
_SET_CONSTRAINT_FIELDS = frozenset(("lbx", "ubx", "lbu", "ubu"))
_SET_COST_FIELDS = frozenset(("yref", "y_ref"))


def install_fast_setters(solver: Any) -> None:
    """Replace ``constraints_set``, ``cost_set`` and ``set`` of a ctypes ``AcadosOcpSolver``
    on the instance by versions that call the same acados C functions with prototypes
    made once (acados' methods declare them on every call).

    Fast is only the plain case: an ``int`` stage in ``[0, N]``, a ``str`` field, a 1-D
    float64 array whose length is the field's size (read once per stage and field from
    acados' ``ocp_nlp_{constraint,cost}_dims_get_from_attr``), and for ``set`` the bound and
    reference fields (``lbx ubx lbu ubu``; ``yref``). Everything else (matrices, ``api=``,
    scalars, other dtypes, other fields, a wrong size or stage) goes to acados' own method,
    with its conversions and its errors."""
    import ctypes

    vp, ci = ctypes.c_void_p, ctypes.c_int
    lib = solver.shared_lib
    with_out, _ = _c_signatures()

    def fn(name: str, *args):
        return ctypes.CFUNCTYPE(ci, *args)(ctypes.cast(getattr(lib, name), vp).value)

    config, dims, nlp_in, nlp_out = (ctypes.cast(p, vp).value for p in (
        solver.nlp_config, solver.nlp_dims, solver.nlp_in, solver.nlp_out))
    N = int(getattr(solver, "N", None) if getattr(solver, "N", None) is not None
            else solver_ocp(solver).dims.N)
    dims_of = {m: fn(f"ocp_nlp_{m}_dims_get_from_attr", vp, vp, vp, ci, ctypes.c_char_p,
                     ctypes.POINTER(ci)) for m in ("constraint", "cost")}
    if with_out:
        cset = fn("ocp_nlp_constraints_model_set", vp, vp, vp, vp, ci, ctypes.c_char_p, vp)

        def set_constraint(stage, field, address):
            cset(config, dims, nlp_in, nlp_out, stage, field, address)
    else:
        cset = fn("ocp_nlp_constraints_model_set", vp, vp, vp, ci, ctypes.c_char_p, vp)

        def set_constraint(stage, field, address):
            cset(config, dims, nlp_in, stage, field, address)
    kset = fn("ocp_nlp_cost_model_set", vp, vp, vp, ci, ctypes.c_char_p, vp)

    def set_cost(stage, field, address):
        kset(config, dims, nlp_in, stage, field, address)

    # per stage and field: its bytes and a buffer of its size with the buffer's address
    # (acados copies the values at once; copying into a known buffer is cheaper than
    # taking an array's address through numpy's ``ctypes`` attribute)
    known: dict[tuple[str, int, str], tuple[bytes, np.ndarray, int] | None] = {}
    f64 = np.dtype(np.float64)

    def target(module: str, stage, field_, value_) -> tuple[bytes, int] | None:
        """``(field, address of the values)`` when the call is the plain case, else
        ``None``."""
        if not (type(stage) is int and 0 <= stage <= N and type(field_) is str
                and type(value_) is np.ndarray and value_.ndim == 1 and value_.dtype == f64):
            return None
        key = (module, stage, field_)
        if key not in known:
            out = (ci * 2)(0, 0)
            field = field_.encode("utf-8")
            dims_of[module](config, dims, nlp_out, stage, field, out)
            buf = np.zeros(max(out[0], 1))
            known[key] = (field, buf[:out[0]], buf.ctypes.data) if out[1] == 0 else None
        entry = known[key]
        if entry is None or value_.shape[0] != entry[1].shape[0]:
            return None
        entry[1][...] = value_
        return entry[0], entry[2]

    def model_setter(module: str, set_values, acados_method):
        """``constraints_set`` / ``cost_set``: the plain case fast, else acados' method."""
        def setter(stage_, field_, value_, api="warn"):
            t = target(module, stage_, field_, value_)
            if t is None:
                return acados_method(stage_, field_, value_, api=api)
            set_values(stage_, *t)
            return None
        return setter

    constraints_set = model_setter("constraint", set_constraint, solver.constraints_set)
    cost_set = model_setter("cost", set_cost, solver.cost_set)
    acados_set = solver.set
    set_modules = {**{f: ("constraint", set_constraint) for f in _SET_CONSTRAINT_FIELDS},
                   **{f: ("cost", set_cost) for f in _SET_COST_FIELDS}}

    def set_(stage_, field_, value_):
        how = set_modules.get(field_) if type(field_) is str else None
        t = None if how is None else target(how[0], stage_, field_, value_)
        if t is None:
            return acados_set(stage_, field_, value_)
        how[1](stage_, *t)
        return None

    for f, name in ((constraints_set, "constraints_set"), (cost_set, "cost_set"),
                    (set_, "set")):
        f.__name__, f.__doc__ = name, getattr(type(solver), name).__doc__
        setattr(solver, name, f)


@functools.cache
def has_solver_option(name: str) -> bool:
    """Whether this acados' ``AcadosOcpOptions`` has the option ``name`` (its C library
    knows the option then; an older one ends the process on it in ``options_set``)."""
    return hasattr(acados_template().AcadosOcpOptions(), name)


def without_zoro_description(ocp: Any) -> Any:
    """A shallow copy of ``ocp`` without its ``zoro_description`` (which would make acados
    generate its own zoRO custom update; l4acados renders its own)."""
    out = copy.copy(ocp)
    if "zoro_description" in vars(out):  # a plain attribute before acados 0.4
        vars(out).pop("zoro_description")
    elif getattr(out, "zoro_description", None) is not None:
        out.zoro_description = None  # a property from acados 0.4 on
    return out


def has_batch_solver() -> bool:
    """Whether this acados has ``AcadosOcpBatchSolver`` (acados >= 0.4 built with OpenMP
    solves its instances in parallel; without OpenMP it solves them one after another)."""
    return hasattr(acados_template(), "AcadosOcpBatchSolver")


def set_batch_functionality(ocp: Any) -> None:
    """Compile acados' batch functions (``<name>_acados_batch_solve``, ``..._set_flat``, ...)
    into the solver of ``ocp`` (an OCP l4acados owns; needs :func:`has_batch_solver`)."""
    ocp.solver_options.with_batch_functionality = True


def load_batch_solver(solver: Any, n_batch: int, num_threads: int) -> Any:
    """acados' ``AcadosOcpBatchSolver`` with ``n_batch`` instances of the library a ctypes
    ``solver`` was loaded from (built with :func:`set_batch_functionality`): it generates
    and compiles nothing itself, so the build stays the l4acados cache entry."""
    at = acados_template()
    with quiet(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return at.AcadosOcpBatchSolver(solver_ocp(solver), int(n_batch),
                                       num_threads_in_batch_solve=int(num_threads),
                                       build=False, generate=False, verbose=False,
                                       check_code_reuse_possible=False)


# ------------------------------------------------------------------------------- C API
@functools.cache
def _c_signatures() -> tuple[bool, bool]:
    """(constraints_model_set takes ``out``, ocp_nlp_get takes ``config``), read from the
    installed ``ocp_nlp_interface.h``."""
    header = acados().include_dir / "acados_c" / "ocp_nlp_interface.h"
    text = re.sub(r"\s+", " ", header.read_text())
    m = re.search(r"int ocp_nlp_constraints_model_set\(([^)]*)\)", text)
    n = re.search(r"void ocp_nlp_get\(([^)]*)\)", text)
    if m is None or n is None:
        raise RuntimeError(f"{header}: expected declarations of ocp_nlp_constraints_model_set "
                           "and ocp_nlp_get")
    with_out = "ocp_nlp_out" in m.group(1)
    get_with_config = "ocp_nlp_config" in n.group(1)
    return with_out, get_with_config


@functools.cache
def qp_bounds_set_in_preparation() -> bool:
    """Whether this acados copies the NLP's bounds into its QP in the preparation phase
    (``rti_phase 1``), so that bounds set between the phases reach only the next QP.

    Read from the installed ``ocp_nlp_constraints_common.h``: acados >= 0.4 has a separate
    ``update_qp_vectors`` in the constraint modules' config, run in the feedback phase;
    before, ``update_qp_matrices`` (preparation) also evaluated the bounds.
    """
    header = (acados().include_dir / "acados" / "ocp_nlp" /
              "ocp_nlp_constraints_common.h")
    text = header.read_text()
    if "(*update_qp_matrices)" not in text:
        raise RuntimeError(f"{header}: expected the constraint modules' update_qp_matrices")
    return "(*update_qp_vectors)" not in text


def c_compat_header() -> str:
    """``l4a_acados_compat.h``: the acados C calls l4acados' custom updates make, as macros
    with one signature for every acados version."""
    with_out, get_with_config = _c_signatures()
    set_call = ("ocp_nlp_constraints_model_set(config, dims, in, out, stage, field, value)"
                if with_out else
                "ocp_nlp_constraints_model_set(config, dims, in, stage, field, value)")
    get_call = ("ocp_nlp_get(config, solver, field, value)" if get_with_config
                else "ocp_nlp_get(solver, field, value)")
    return (
        "/* l4acados: acados C API differences, generated for the installed acados. */\n"
        "#ifndef L4A_ACADOS_COMPAT_H_\n#define L4A_ACADOS_COMPAT_H_\n"
        '#include "acados_c/ocp_nlp_interface.h"\n'
        "#define L4A_CONSTRAINTS_MODEL_SET(config, dims, in, out, stage, field, value) \\\n"
        f"    {set_call}\n"
        "#define L4A_NLP_GET(config, solver, field, value) \\\n"
        f"    {get_call}\n"
        "/* 1: the QP takes the bounds in rti_phase 1 (acados < 0.4), 0: in rti_phase 2 */\n"
        f"#define L4A_QP_BOUNDS_IN_PREPARATION {int(qp_bounds_set_in_preparation())}\n"
        "#endif\n")
