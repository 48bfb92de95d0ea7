/* Internal entry points shared by the library's sources: the same computations as the public
 * functions, from the link directions computed once per tick (they only avoid recomputing
 * them; fivebar_jax/model/closed_form.py is the reference for every formula). */
#ifndef FIVEBAR_INTERNAL_H
#define FIVEBAR_INTERNAL_H

#include "fivebar/fivebar.h"

/* Unit vectors along links 2, 3, 4, 5 (closed_form.directions); NaN where the loop cannot
 * close. */
typedef struct {
    double e2[2], e3[2], e4[2], e5[2];
} fb__directions_t;

void fb__directions(const fb_model *m, const double th[2], fb__directions_t *d);
void fb__passive_jacobian_d(const fb_model *m, const fb__directions_t *d, double jp[4]);
void fb__passive_bias_d(const fb_model *m, const fb__directions_t *d, double w2, double w3,
                        double w4, double w5, double bias[2]);
void fb__singularity_d(const fb__directions_t *d, double *type1, double *type2);
void fb__inverse_dynamics_d(const fb_model *m, const fb__directions_t *d, const double w[2],
                            const double alpha[2], double tau[2]);
void fb__ctc_torque_d(const fb_model *m, const fb_gains *g, const fb__directions_t *d,
                      const double th[2], const double w[2], const double th_ref[2],
                      const double w_ref[2], const double a_ref[2], const double int_e[2],
                      double tau[2]);

#endif
