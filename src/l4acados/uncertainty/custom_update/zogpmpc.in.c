/*
 * Zero-order GP-MPC custom update of l4acados, rendered for one problem:
 * N = {{ N }}, nx = {{ nx }}, nu = {{ nu }}, nd = {{ nd }} (residual outputs),
 * ng = {{ ng }}, nh = {{ nh }}, ng_e = {{ ng_e }}, nh_e = {{ nh_e }}; structure tag {{ tag }}.
 *
 * Called between acados' rti_phase 1 (QP matrices linearized at the current iterate) and
 * rti_phase 2 (QP solve). With A_k, B_k the QP's dynamics Jacobians (read from the QP's
 * BAbt = [B^T; A^T; b^T] blocks, as ocp_nlp_get_at_stage does, without its per-call
 * overhead),
 *
 *   Sigma_0     = P0,
 *   Sigma_{k+1} = (A_k + B_k K) Sigma_k (A_k + B_k K)^T + B_d Sigma^d_k B_d^T + W,
 *
 * W = G Sigma_w G^T, and every selected bound is moved inwards by
 *   beta_j = gamma_j sqrt((C_j + D_j K) Sigma_k (C_j + D_j K)^T),
 * with C_j, D_j the QP's constraint Jacobians (DCt = [D^T; C^T]; unit rows for bounds)
 * and s2_j the predictive variance of a learned constraint row (a GP's, at the iterate;
 * zero for every other row; only fields with learned rows carry the s2 block).
 * The tightened bounds are written with ocp_nlp_constraints_model_set and enter the QP of
 * rti_phase 2. acados >= 0.4 copies the bounds into the QP in rti_phase 2; an older acados
 * (L4A_QP_BOUNDS_IN_PREPARATION, detected from its headers by l4acados._compat) already
 * did so in rti_phase 1, from the bounds then in the model. There, every written entry j
 * also moves the QP's bound by the change of the model bound (acados' layout, for QP
 * d = [lb - c; c - ub] at the iterate's constraint values c; upper part negated):
 *   d[o + j]      += lb_new[j] - lb_model[j]      (lower bound fields)
 *   d[ni + o + j] -= ub_new[j] - ub_model[j]      (upper bound fields, ni = nb + ng + nh),
 * o the field's offset in [lbu, lbx, lg, lh] (0, nbu, nb, nb + ng); the same change goes
 * to the copies of d that acados keeps (the constraint module's fun, the NLP's ineq_fun),
 * so residuals and a later copy into the QP agree.
 *
 * data protocol (double array; matrices row-major):
 *   data[0] = 1 (configure): [1, status, K, W, B_d, gamma, nominal bounds]     length {{ cfg_len }}
 *   data[0] = 2 (update):    [2, status, P0, Sigma^d, s2, out beta]             length {{ upd_len }}
 *   data[0] = 3 (read):      [3, status, out Sigma_0..Sigma_N]                  length {{ read_len }}
 * data[1] receives the status: 0 ok, -1 wrong length, -2 not configured / nothing computed,
 * -3 unknown command, -4 no QP memory in the solver.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "acados_c/ocp_nlp_interface.h"
#include "l4a_acados_compat.h"
#if L4A_QP_BOUNDS_IN_PREPARATION
#include "acados/ocp_nlp/ocp_nlp_common.h"
#include "acados/ocp_nlp/ocp_nlp_constraints_bgh.h"
#endif
#include "blasfeo_d_aux.h"
#include "blasfeo_d_blasfeo_api.h"

#include "{{ header }}"

#define L4A_N {{ N }}
#define L4A_NX {{ nx }}
#define L4A_NU {{ nu }}
#define L4A_ND {{ nd }}
#define L4A_NC {{ nc }}          /* rows of the QP's C, D at stages 0..N-1 (ng + nh) */
#define L4A_NC_E {{ nc_e }}      /* rows of the QP's C at stage N (ng_e + nh_e) */
#define L4A_NC_MAX {{ nc_max }}
#define L4A_BOUND_MAX {{ bound_max }}

#define L4A_CFG_LEN {{ cfg_len }}
#define L4A_CFG_K {{ cfg_K }}
#define L4A_CFG_W {{ cfg_W }}
#define L4A_CFG_BD {{ cfg_Bd }}
#define L4A_CFG_GAMMA {{ cfg_gamma }}
#define L4A_CFG_NOMINAL {{ cfg_nominal }}
#define L4A_NGAMMA {{ n_gamma }}
#define L4A_NNOMINAL {{ n_nominal }}

#define L4A_UPD_LEN {{ upd_len }}
#define L4A_UPD_P0 {{ upd_P0 }}
#define L4A_UPD_SD {{ upd_Sd }}
#define L4A_UPD_VAR {{ upd_var }}
#define L4A_UPD_BETA {{ upd_beta }}
#define L4A_READ_LEN {{ read_len }}

typedef struct
{
    int configured;
    int computed;
    void *raw;
    struct blasfeo_dmat Sigma[L4A_N + 1];  /* nx x nx */
    struct blasfeo_dmat AK, T, W;           /* nx x nx */
    struct blasfeo_dmat BA;                 /* nx x (nu + nx): [B, A] */
    struct blasfeo_dmat K, KS;              /* nu x nx */
    struct blasfeo_dmat KSK;                /* nu x nu */
    struct blasfeo_dmat Bd, BdSd;           /* nx x nd */
    struct blasfeo_dmat Sd;                 /* nd x nd */
    struct blasfeo_dmat CK, CKS;            /* nc_max x nx */
    struct blasfeo_dmat DC;                 /* nc_max x (nu + nx): [D, C] */
    struct blasfeo_dmat V;                  /* nc_max x nc_max */
    double *gamma;
    double *nominal;
    double *bound;
    ocp_nlp_out *out;                       /* the iterate (acados >= 0.4 sets bounds with it) */
    ocp_nlp_memory *nlp_mem;                /* acados' NLP memory (its QP) */
} l4a_memory;

#if L4A_QP_BOUNDS_IN_PREPARATION
/* The QP of this acados holds the bounds of rti_phase 1: move it (and acados' copies of
 * its bound residuals) by the change from the model's bound to `bound`, before `bound` is
 * written into the model. `lower`: a lower bound field; `part`: 0 lbu/ubu, 1 lbx/ubx,
 * 2 lg/ug, 3 lh/uh; `size` entries. */
static void l4a_shift_qp_bounds(ocp_nlp_config *config, ocp_nlp_dims *dims, ocp_nlp_in *in,
                                l4a_memory *mem, int k, int lower, int part, int size,
                                const double *bound)
{
    ocp_nlp_constraints_bgh_dims *cd = (ocp_nlp_constraints_bgh_dims *) dims->constraints[k];
    ocp_nlp_constraints_bgh_model *model = (ocp_nlp_constraints_bgh_model *) in->constraints[k];
    ocp_nlp_memory *nlp_mem = mem->nlp_mem;
    const int ni = cd->nb + cd->ng + cd->nh;
    const int offsets[4] = { 0, cd->nbu, cd->nb, cd->nb + cd->ng };
    const int o = offsets[part] + (lower ? 0 : ni);
    const double sign = lower ? 1.0 : -1.0;
    struct blasfeo_dvec *vec[3] = {
        nlp_mem->qp_in->d + k, nlp_mem->ineq_fun + k,
        config->constraints[k]->memory_get_fun_ptr(nlp_mem->constraints[k]) };
    for (int v = 0; v < 3; v++)
    {
        int seen = 0;  /* a buffer shared by two of them moves once */
        for (int w = 0; w < v; w++)
            seen |= vec[w]->pa == vec[v]->pa;
        if (seen)
            continue;
        for (int j = 0; j < size; j++)
            BLASFEO_DVECEL(vec[v], o + j) += sign * (bound[j] - BLASFEO_DVECEL(&model->d, o + j));
    }
}
#endif

static int l4a_max1(int n) { return n > 0 ? n : 1; }

static size_t l4a_matsize(int m, int n)
{
    size_t s = blasfeo_memsize_dmat(l4a_max1(m), l4a_max1(n));
    return (s + 63) / 64 * 64;
}

static void l4a_create(int m, int n, struct blasfeo_dmat *M, char **ptr)
{
    blasfeo_create_dmat(l4a_max1(m), l4a_max1(n), M, *ptr);
    *ptr += l4a_matsize(m, n);
    blasfeo_dgese(l4a_max1(m), l4a_max1(n), 0.0, M, 0, 0);
}

int l4a_zogpmpc_{{ tag }}_init(ocp_nlp_config *config, ocp_nlp_dims *dims, ocp_nlp_in *in,
                               ocp_nlp_solver *solver, void **memory)
{
    (void) config; (void) dims; (void) in; (void) solver;
    const int nx = L4A_NX, nu = L4A_NU, nd = L4A_ND, nc = L4A_NC_MAX;
    size_t size = 0;
    size += (L4A_N + 1 + 3) * l4a_matsize(nx, nx);
    size += l4a_matsize(nx, nu + nx) + 2 * l4a_matsize(nu, nx) + l4a_matsize(nu, nu);
    size += 2 * l4a_matsize(nx, nd) + l4a_matsize(nd, nd);
    size += 2 * l4a_matsize(nc, nx) + l4a_matsize(nc, nu + nx) + l4a_matsize(nc, nc);
    size_t ndouble = L4A_NGAMMA + L4A_NNOMINAL + L4A_BOUND_MAX + 3;
    size += ndouble * sizeof(double);

    l4a_memory *mem = (l4a_memory *) calloc(1, sizeof(l4a_memory));
    if (mem == NULL) { *memory = NULL; return -1; }
    mem->raw = calloc(1, size + 64);
    if (mem->raw == NULL) { free(mem); *memory = NULL; return -1; }
    char *ptr = (char *) (((uintptr_t) mem->raw + 63) & ~((uintptr_t) 63));

    for (int k = 0; k <= L4A_N; k++)
        l4a_create(nx, nx, &mem->Sigma[k], &ptr);
    l4a_create(nx, nx, &mem->AK, &ptr);
    l4a_create(nx, nx, &mem->T, &ptr);
    l4a_create(nx, nx, &mem->W, &ptr);
    l4a_create(nx, nu + nx, &mem->BA, &ptr);
    l4a_create(nu, nx, &mem->K, &ptr);
    l4a_create(nu, nx, &mem->KS, &ptr);
    l4a_create(nu, nu, &mem->KSK, &ptr);
    l4a_create(nx, nd, &mem->Bd, &ptr);
    l4a_create(nx, nd, &mem->BdSd, &ptr);
    l4a_create(nd, nd, &mem->Sd, &ptr);
    l4a_create(nc, nx, &mem->CK, &ptr);
    l4a_create(nc, nx, &mem->CKS, &ptr);
    l4a_create(nc, nu + nx, &mem->DC, &ptr);
    l4a_create(nc, nc, &mem->V, &ptr);
    double *d = (double *) ptr;
    mem->gamma = d;
    d += L4A_NGAMMA + 1;
    mem->nominal = d;
    d += L4A_NNOMINAL + 1;
    mem->bound = d;
    mem->configured = 0;
    mem->computed = 0;
    *memory = mem;
    return 0;
}

int l4a_zogpmpc_{{ tag }}_free(void *memory)
{
    l4a_memory *mem = (l4a_memory *) memory;
    if (mem != NULL)
    {
        free(mem->raw);
        free(mem);
    }
    return 0;
}

static void l4a_configure(l4a_memory *mem, const double *data)
{
    /* row-major (r x c) == column-major transpose: pack_tran(c, r, ., ld = c) */
    blasfeo_pack_tran_dmat(L4A_NX, L4A_NU, (double *) data + L4A_CFG_K, L4A_NX, &mem->K, 0, 0);
    blasfeo_pack_tran_dmat(L4A_NX, L4A_NX, (double *) data + L4A_CFG_W, L4A_NX, &mem->W, 0, 0);
{%- if nd > 0 %}
    blasfeo_pack_tran_dmat(L4A_ND, L4A_NX, (double *) data + L4A_CFG_BD, L4A_ND, &mem->Bd, 0, 0);
{%- endif %}
    memcpy(mem->gamma, data + L4A_CFG_GAMMA, L4A_NGAMMA * sizeof(double));
    memcpy(mem->nominal, data + L4A_CFG_NOMINAL, L4A_NNOMINAL * sizeof(double));
    mem->configured = 1;
}

{#- one tightened field at stage `k`; `var` is the matrix whose diagonal holds the variances #}
{%- macro tighten(f, var) %}
    {   /* {{ f.key }}: {{ "raise" if f.lower else "lower" }} entries {{ f.idx | list }} of "{{ f.field }}" */
        static const int idx[{{ f.n }}] = { {{ f.idx | join(", ") }} };
        static const int row[{{ f.n }}] = { {{ f.rows | join(", ") }} };
        const int s = k - {{ f.stages[0] }};
        const double *nominal = mem->nominal + {{ f.nominal_offset }} + s * {{ f.size }};
        double *beta = data + L4A_UPD_BETA + {{ f.beta_offset }} + s * {{ f.n }};
{%- if f.learned %}
        /* learned rows: + the model's predictive variance (zero for the other entries) */
        const double *s2 = data + L4A_UPD_VAR + {{ f.var_offset }} + s * {{ f.n }};
{%- endif %}
        memcpy(mem->bound, nominal, {{ f.size }} * sizeof(double));
        for (int j = 0; j < {{ f.n }}; j++)
        {
            double v = blasfeo_dgeex1({{ var }}, row[j], row[j]){% if f.learned %} + s2[j]{% endif %};
            double b = mem->gamma[{{ f.gamma_offset }} + j] * sqrt(v > 0.0 ? v : 0.0);
            beta[j] = b;
            mem->bound[idx[j]] {{ "+=" if f.lower else "-=" }} b;
        }
#if L4A_QP_BOUNDS_IN_PREPARATION
        l4a_shift_qp_bounds(config, dims, in, mem, k, {{ 1 if f.lower else 0 }}, {{ {"bu": 0, "bx": 1, "g": 2, "h": 3}[f.field[1:]] }}, {{ f.size }}, mem->bound);
#endif
        L4A_CONSTRAINTS_MODEL_SET(config, dims, in, mem->out, k, "{{ f.field }}", mem->bound);
    }
{%- endmacro %}

{%- macro var_of(f) -%}
{%- if f.kind == "x" -%} Sig {%- elif f.kind == "u" -%} &mem->KSK {%- else -%} &mem->V {%- endif -%}
{%- endmacro %}

/* K Sigma K^T into KSK */
static void l4a_input_variance(l4a_memory *mem, struct blasfeo_dmat *Sig)
{
    blasfeo_dgemm_nn(L4A_NU, L4A_NX, L4A_NX, 1.0, &mem->K, 0, 0, Sig, 0, 0, 0.0,
                     &mem->KS, 0, 0, &mem->KS, 0, 0);
    blasfeo_dgemm_nt(L4A_NU, L4A_NU, L4A_NX, 1.0, &mem->KS, 0, 0, &mem->K, 0, 0, 0.0,
                     &mem->KSK, 0, 0, &mem->KSK, 0, 0);
}

/* (C + D K) Sigma (C + D K)^T into V, from the QP's DCt at stage k (nu_k = 0: C only) */
static void l4a_constraint_variance(ocp_qp_in *qp, l4a_memory *mem, int k, int nc, int nu_k,
                                    struct blasfeo_dmat *Sig)
{
    /* DC = DCt^T = [D, C] */
    blasfeo_dgetr(nu_k + L4A_NX, nc, qp->DCt + k, 0, 0, &mem->DC, 0, 0);
    if (nu_k > 0)
    {
        blasfeo_dgemm_nn(nc, L4A_NX, nu_k, 1.0, &mem->DC, 0, 0, &mem->K, 0, 0, 1.0,
                         &mem->DC, 0, nu_k, &mem->CK, 0, 0);
    }
    else
    {
        blasfeo_dgecp(nc, L4A_NX, &mem->DC, 0, 0, &mem->CK, 0, 0);
    }
    blasfeo_dgemm_nn(nc, L4A_NX, L4A_NX, 1.0, &mem->CK, 0, 0, Sig, 0, 0, 0.0,
                     &mem->CKS, 0, 0, &mem->CKS, 0, 0);
    blasfeo_dgemm_nt(nc, nc, L4A_NX, 1.0, &mem->CKS, 0, 0, &mem->CK, 0, 0, 0.0,
                     &mem->V, 0, 0, &mem->V, 0, 0);
}

/* stage 0: input bounds only (the state is fixed to the measured x0) */
static void l4a_tighten_first(ocp_nlp_config *config, ocp_nlp_dims *dims, ocp_nlp_in *in,
                              l4a_memory *mem, double *data)
{
    (void) config; (void) dims; (void) in; (void) data;
{%- if first %}
    const int k = 0;
    struct blasfeo_dmat *Sig = &mem->Sigma[0];
    (void) Sig;
    l4a_input_variance(mem, &mem->Sigma[0]);
{%- for f in first %}{{ tighten(f, var_of(f)) }}{% endfor %}
{%- else %}
    (void) mem;
{%- endif %}
}

/* stages 1..N-1 */
static void l4a_tighten_path(ocp_nlp_config *config, ocp_nlp_dims *dims, ocp_nlp_in *in,
                             ocp_qp_in *qp, l4a_memory *mem, int k, double *data)
{
    (void) config; (void) dims; (void) in; (void) qp; (void) data;
{%- if path %}
    struct blasfeo_dmat *Sig = &mem->Sigma[k];
    (void) Sig;
{%- if path_u %}
    l4a_input_variance(mem, Sig);
{%- endif %}
{%- if path_gh %}
    l4a_constraint_variance(qp, mem, k, L4A_NC, L4A_NU, Sig);
{%- endif %}
{%- for f in path %}{{ tighten(f, var_of(f)) }}{% endfor %}
{%- else %}
    (void) mem; (void) k;
{%- endif %}
}

/* stage N */
static void l4a_tighten_terminal(ocp_nlp_config *config, ocp_nlp_dims *dims, ocp_nlp_in *in,
                                 ocp_qp_in *qp, l4a_memory *mem, double *data)
{
    (void) config; (void) dims; (void) in; (void) qp; (void) data;
{%- if terminal %}
    const int k = L4A_N;
    struct blasfeo_dmat *Sig = &mem->Sigma[L4A_N];
    (void) Sig;
{%- if terminal_gh %}
    l4a_constraint_variance(qp, mem, k, L4A_NC_E, 0, Sig);
{%- endif %}
{%- for f in terminal %}{{ tighten(f, var_of(f)) }}{% endfor %}
{%- else %}
    (void) mem;
{%- endif %}
}

static int l4a_propagate_and_tighten(ocp_nlp_config *config, ocp_nlp_dims *dims,
                                     ocp_nlp_in *in, ocp_nlp_solver *solver,
                                     l4a_memory *mem, double *data)
{
    const int nx = L4A_NX, nu = L4A_NU;
    ocp_nlp_memory *nlp_mem = NULL;
    L4A_NLP_GET(config, solver, "nlp_mem", &nlp_mem);
    if (nlp_mem == NULL || nlp_mem->qp_in == NULL)
        return -4;
    ocp_qp_in *qp = nlp_mem->qp_in;
    mem->nlp_mem = nlp_mem;
    blasfeo_pack_tran_dmat(nx, nx, data + L4A_UPD_P0, nx, &mem->Sigma[0], 0, 0);
    l4a_tighten_first(config, dims, in, mem, data);
    for (int k = 0; k < L4A_N; k++)
    {
        /* BA = BAbt^T (first nu + nx rows) = [B, A];  AK = A + B K */
        blasfeo_dgetr(nu + nx, nx, qp->BAbt + k, 0, 0, &mem->BA, 0, 0);
        blasfeo_dgemm_nn(nx, nx, nu, 1.0, &mem->BA, 0, 0, &mem->K, 0, 0, 1.0,
                         &mem->BA, 0, nu, &mem->AK, 0, 0);
        /* Sigma_{k+1} = AK Sigma_k AK^T + W */
        blasfeo_dgemm_nn(nx, nx, nx, 1.0, &mem->AK, 0, 0, &mem->Sigma[k], 0, 0, 0.0,
                         &mem->T, 0, 0, &mem->T, 0, 0);
        blasfeo_dgemm_nt(nx, nx, nx, 1.0, &mem->T, 0, 0, &mem->AK, 0, 0, 1.0,
                         &mem->W, 0, 0, &mem->Sigma[k + 1], 0, 0);
{%- if nd > 0 %}
        /* + B_d Sigma^d_k B_d^T */
        blasfeo_pack_tran_dmat(L4A_ND, L4A_ND, data + L4A_UPD_SD + k * L4A_ND * L4A_ND, L4A_ND,
                               &mem->Sd, 0, 0);
        blasfeo_dgemm_nn(nx, L4A_ND, L4A_ND, 1.0, &mem->Bd, 0, 0, &mem->Sd, 0, 0, 0.0,
                         &mem->BdSd, 0, 0, &mem->BdSd, 0, 0);
        blasfeo_dgemm_nt(nx, nx, L4A_ND, 1.0, &mem->BdSd, 0, 0, &mem->Bd, 0, 0, 1.0,
                         &mem->Sigma[k + 1], 0, 0, &mem->Sigma[k + 1], 0, 0);
{%- endif %}
        if (k + 1 < L4A_N)
            l4a_tighten_path(config, dims, in, qp, mem, k + 1, data);
    }
    l4a_tighten_terminal(config, dims, in, qp, mem, data);
    mem->computed = 1;
    return 0;
}

static void l4a_read(l4a_memory *mem, double *data)
{
    for (int k = 0; k <= L4A_N; k++)
        blasfeo_unpack_tran_dmat(L4A_NX, L4A_NX, &mem->Sigma[k], 0, 0,
                                 data + 2 + k * L4A_NX * L4A_NX, L4A_NX);
}

int l4a_zogpmpc_{{ tag }}_update(ocp_nlp_config *config, ocp_nlp_dims *dims, ocp_nlp_in *in,
                                 ocp_nlp_out *out, ocp_nlp_solver *solver, void *memory,
                                 double *data, int data_len)
{
    l4a_memory *mem = (l4a_memory *) memory;
    if (data_len < 2 || mem == NULL)
        return -1;
    mem->out = out;
    int command = (int) data[0];
    if (command == 1)
    {
        if (data_len != L4A_CFG_LEN) { data[1] = -1.0; return -1; }
        l4a_configure(mem, data);
    }
    else if (command == 2)
    {
        if (data_len != L4A_UPD_LEN) { data[1] = -1.0; return -1; }
        if (!mem->configured) { data[1] = -2.0; return -2; }
        int status = l4a_propagate_and_tighten(config, dims, in, solver, mem, data);
        if (status != 0) { data[1] = (double) status; return status; }
    }
    else if (command == 3)
    {
        if (data_len != L4A_READ_LEN) { data[1] = -1.0; return -1; }
        if (!mem->computed) { data[1] = -2.0; return -2; }
        l4a_read(mem, data);
    }
    else
    {
        data[1] = -3.0;
        return -3;
    }
    data[1] = 0.0;
    return 0;
}
