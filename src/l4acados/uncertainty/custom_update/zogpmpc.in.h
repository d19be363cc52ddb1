/*
 * Zero-order GP-MPC custom update of l4acados (declarations), rendered for one problem:
 * N = {{ N }}, nx = {{ nx }}, nu = {{ nu }}, nd = {{ nd }}; structure tag {{ tag }}.
 *
 * acados' generated solver includes this header and calls
 * custom_update_init_function(capsule), custom_update_function(capsule, data, data_len) and
 * custom_update_terminate_function(capsule). They are macros here, so that the compiled
 * functions need no model-specific capsule type (whose name is only fixed after hashing).
 */
#ifndef L4A_ZOGPMPC_{{ tag }}_H_
#define L4A_ZOGPMPC_{{ tag }}_H_

#include "acados_c/ocp_nlp_interface.h"

int l4a_zogpmpc_{{ tag }}_init(ocp_nlp_config *config, ocp_nlp_dims *dims, ocp_nlp_in *in,
                               ocp_nlp_solver *solver, void **memory);
int l4a_zogpmpc_{{ tag }}_update(ocp_nlp_config *config, ocp_nlp_dims *dims, ocp_nlp_in *in,
                                 ocp_nlp_out *out, ocp_nlp_solver *solver, void *memory,
                                 double *data, int data_len);
int l4a_zogpmpc_{{ tag }}_free(void *memory);

#define custom_update_init_function(capsule)                                              \
    l4a_zogpmpc_{{ tag }}_init((capsule)->nlp_config, (capsule)->nlp_dims,                    \
                               (capsule)->nlp_in, (capsule)->nlp_solver,                      \
                               &((capsule)->custom_update_memory))
#define custom_update_function(capsule, data, data_len)                                   \
    l4a_zogpmpc_{{ tag }}_update((capsule)->nlp_config, (capsule)->nlp_dims,                  \
                                 (capsule)->nlp_in, (capsule)->nlp_out,                       \
                                 (capsule)->nlp_solver, (capsule)->custom_update_memory,      \
                                 (data), (data_len))
#define custom_update_terminate_function(capsule)                                         \
    l4a_zogpmpc_{{ tag }}_free((capsule)->custom_update_memory)

#endif  /* L4A_ZOGPMPC_{{ tag }}_H_ */
