/* Kinematics against independent references: the loop closure itself, finite differences of the
 * position maps, and the identities between the Jacobians. */
#include <string.h>

#include "check.h"

#define H 1e-6

int main(int argc, char **argv)
{
    fb_gain_file gf;
    const fb_model *m;
    int n;
    if (argc < 2) return 2;
    gf = load_or_die(argv[1]);
    m = &gf.model;

    for (n = 0; n < 500; ++n) {
        double th[2], xy[2], back[2], th34[2], c[2], d[2], j[4], ji[4], jp[4], w[2], al[2];
        double t1, t2;
        int col, i;
        random_configuration(m, th);
        fb_forward_kinematics(m, th, xy);
        fb_inverse_kinematics(m, xy, NULL, back);
        CHECK_CLOSE(back[0], th[0], 1e-11, "IK(FK(theta))[0]");
        CHECK_CLOSE(back[1], th[1], 1e-11, "IK(FK(theta))[1]");

        /* the loop closes: C + L3 e(t3) = P = D + L4 e(t4), |C - B| = L2, |D - A| = L5 */
        fb_passive_angles(m, th, th34);
        fb_knee_points(m, th, c, d);
        CHECK_CLOSE(c[0] + m->lengths[2] * cos(th34[0]), xy[0], 1e-13, "loop closure x");
        CHECK_CLOSE(c[1] + m->lengths[2] * sin(th34[0]), xy[1], 1e-13, "loop closure y");
        CHECK_CLOSE(hypot(c[0] - m->lengths[0], c[1]), m->lengths[1], 1e-13, "|BC| = L2");
        CHECK_CLOSE(hypot(d[0], d[1]), m->lengths[4], 1e-13, "|AD| = L5");
        /* working mode: sign of cross(P - base, knee - base) */
        CHECK(((xy[0] - m->lengths[0]) * c[1] - xy[1] * (c[0] - m->lengths[0]) > 0 ? 1 : -1)
                  == m->working_mode[0], "working mode of leg 2");
        CHECK((xy[0] * d[1] - xy[1] * d[0] > 0 ? 1 : -1) == m->working_mode[1],
              "working mode of leg 5");

        /* J = dP/dtheta and Jp = d(theta3, theta4)/dtheta by central differences */
        fb_jacobian(m, th, j);
        fb_inverse_jacobian(m, th, ji);
        fb_passive_jacobian(m, th, jp);
        for (col = 0; col < 2; ++col) {
            double tp[2], tm[2], xp[2], xm[2], pp[2], pm[2];
            memcpy(tp, th, sizeof tp);
            memcpy(tm, th, sizeof tm);
            tp[col] += H;
            tm[col] -= H;
            fb_forward_kinematics(m, tp, xp);
            fb_forward_kinematics(m, tm, xm);
            fb_passive_angles(m, tp, pp);
            fb_passive_angles(m, tm, pm);
            for (i = 0; i < 2; ++i) {
                CHECK_CLOSE(j[2 * i + col], (xp[i] - xm[i]) / (2 * H), 1e-7, "J vs FD");
                CHECK_CLOSE(jp[2 * i + col], (pp[i] - pm[i]) / (2 * H), 1e-6, "Jp vs FD");
            }
        }
        for (i = 0; i < 2; ++i)
            for (col = 0; col < 2; ++col)
                CHECK_CLOSE(ji[2 * i] * j[col] + ji[2 * i + 1] * j[2 + col], i == col ? 1.0 : 0.0,
                            1e-10, "Jinv J = I");

        /* acceleration: A_P = J alpha + (dJ/dt) w, dJ/dt w by differences along w; the inverse
         * acceleration kinematics must give (theta, omega, alpha) back */
        w[0] = uniform(-3, 3);
        w[1] = uniform(-3, 3);
        al[0] = uniform(-20, 20);
        al[1] = uniform(-20, 20);
        {
            double tp[2] = {th[0] + H * w[0], th[1] + H * w[1]};
            double tm[2] = {th[0] - H * w[0], th[1] - H * w[1]};
            double jpp[4], jmm[4], jpp_p[4], jpm_p[4], v[2], a[2], bias[2], rth[2], rw[2], ral[2];
            fb_jacobian(m, tp, jpp);
            fb_jacobian(m, tm, jmm);
            for (i = 0; i < 2; ++i) {
                v[i] = j[2 * i] * w[0] + j[2 * i + 1] * w[1];
                a[i] = j[2 * i] * al[0] + j[2 * i + 1] * al[1]
                       + ((jpp[2 * i] - jmm[2 * i]) * w[0] + (jpp[2 * i + 1] - jmm[2 * i + 1]) * w[1])
                             / (2 * H);
            }
            fb_inverse_acceleration_kinematics(m, xy, v, a, rth, rw, ral);
            for (i = 0; i < 2; ++i) {
                CHECK_CLOSE(rth[i], th[i], 1e-11, "iak theta");
                CHECK_CLOSE(rw[i], w[i], 1e-9, "iak omega");
                CHECK_CLOSE(ral[i], al[i], 2e-5 * (1 + fabs(al[i])), "iak alpha");
            }
            /* passive acceleration bias = (dJp/dt) w */
            fb_passive_jacobian(m, tp, jpp_p);
            fb_passive_jacobian(m, tm, jpm_p);
            fb_passive_acceleration_bias(m, th, w, bias);
            for (i = 0; i < 2; ++i)
                CHECK_CLOSE(bias[i],
                            ((jpp_p[2 * i] - jpm_p[2 * i]) * w[0]
                             + (jpp_p[2 * i + 1] - jpm_p[2 * i + 1]) * w[1]) / (2 * H),
                            1e-5 * (1 + fabs(bias[i])), "passive bias vs FD");
        }

        fb_singularity_measures(m, th, &t1, &t2);
        CHECK(t1 > 0 && t1 <= 1 && t2 > 0 && t2 <= 1, "measures in (0, 1]: %g %g", t1, t2);
    }

    /* near-singular configurations */
    {
        /* leg 2 stretched: P on the circle of radius L2 + L3 about B -> type 1 = 0 */
        double xy[2], th[2], t1, t2, r = m->lengths[1] + m->lengths[2];
        double xk, yk, phi;
        xy[0] = m->lengths[0] + r * cos(2.0);
        xy[1] = r * sin(2.0);
        fb_inverse_kinematics(m, xy, NULL, th);
        fb_singularity_measures(m, th, &t1, &t2);
        CHECK(t1 < 1e-6, "stretched leg 2: type1 = %g", t1);
        /* knees C and D almost together: links 3 and 4 almost aligned -> type 2 small */
        xk = 0.5 * m->lengths[0];
        yk = sqrt(m->lengths[4] * m->lengths[4] - xk * xk);
        phi = atan2(yk, xk);
        th[0] = atan2(yk, xk - m->lengths[0]);
        th[1] = phi + 0.01;
        fb_singularity_measures(m, th, &t1, &t2);
        CHECK(t2 < 0.02 && t2 > 0, "knees together: type2 = %g", t2);
        /* knees exactly together: the loop's shape is undefined -> NaN */
        th[1] = phi;
        fb_singularity_measures(m, th, &t1, &t2);
        CHECK(t2 != t2 || t2 < 1e-6, "knees coincide: type2 = %g", t2);
    }
    return check_report("test_kinematics");
}
