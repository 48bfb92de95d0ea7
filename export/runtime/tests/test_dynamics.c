/* Dynamics against independent references: potential and kinetic energy of the bodies computed
 * here from their positions (finite differences for velocities and gradients), Lagrange's
 * equations for C w, the inverse/forward pair, and energy conservation of the simulated plant.
 * Run on the file's model and on a variant with payload, centre-of-mass angles and armature. */
#include <string.h>

#include "check.h"

#define H 1e-6

/* Centre-of-mass positions (x, y) and angles of links 2, 3, 4, 5 and the payload at P. */
static void bodies(const fb_model *m, const double th[2], double pos[5][2], double ang[5])
{
    double th34[2], c[2], d[2];
    const double *r = m->com_distance, *b = m->com_angle;
    double t2 = th[0], t5 = th[1], t3, t4;
    fb_passive_angles(m, th, th34);
    fb_knee_points(m, th, c, d);
    t3 = th34[0];
    t4 = th34[1];
    pos[0][0] = m->lengths[0] + r[0] * cos(t2 + b[0]);
    pos[0][1] = r[0] * sin(t2 + b[0]);
    pos[1][0] = c[0] + r[1] * cos(t3 + b[1]);
    pos[1][1] = c[1] + r[1] * sin(t3 + b[1]);
    pos[2][0] = d[0] + r[2] * cos(t4 + b[2]);
    pos[2][1] = d[1] + r[2] * sin(t4 + b[2]);
    pos[3][0] = r[3] * cos(t5 + b[3]);
    pos[3][1] = r[3] * sin(t5 + b[3]);
    pos[4][0] = c[0] + m->lengths[2] * cos(t3);
    pos[4][1] = c[1] + m->lengths[2] * sin(t3);
    ang[0] = t2; ang[1] = t3; ang[2] = t4; ang[3] = t5; ang[4] = 0.0;
}

static double body_mass(const fb_model *m, int b) { return b < 4 ? m->mass[b] : m->payload_mass; }

static double potential(const fb_model *m, const double th[2])
{
    double pos[5][2], ang[5], u = 0.0;
    int b;
    bodies(m, th, pos, ang);
    for (b = 0; b < 5; ++b) u -= body_mass(m, b) * (m->gravity[0] * pos[b][0] + m->gravity[1] * pos[b][1]);
    return u;
}

static double kinetic_fd(const fb_model *m, const double th[2], const double w[2])
{
    double tp[2] = {th[0] + H * w[0], th[1] + H * w[1]}, tm[2] = {th[0] - H * w[0], th[1] - H * w[1]};
    double pp[5][2], pm[5][2], ap[5], am[5], t = 0.0;
    int b;
    bodies(m, tp, pp, ap);
    bodies(m, tm, pm, am);
    for (b = 0; b < 5; ++b) {
        double vx = (pp[b][0] - pm[b][0]) / (2 * H), vy = (pp[b][1] - pm[b][1]) / (2 * H);
        double om = (ap[b] - am[b]) / (2 * H);
        t += 0.5 * body_mass(m, b) * (vx * vx + vy * vy);
        if (b < 4) t += 0.5 * m->inertia[b] * om * om;
    }
    t += 0.5 * (m->act.armature[0] * w[0] * w[0] + m->act.armature[1] * w[1] * w[1]);
    return t;
}

static double energy(const fb_model *m, const double th[2], const double w[2])
{
    double mm[4], cw[2], g[2];
    fb_dynamics_terms(m, th, w, mm, cw, g);
    return 0.5 * (w[0] * (mm[0] * w[0] + mm[1] * w[1]) + w[1] * (mm[2] * w[0] + mm[3] * w[1]))
           + potential(m, th);
}

static void check_model(const fb_model *m)
{
    int n, i, j;
    for (n = 0; n < 300; ++n) {
        double th[2], w[2], al[2], mm[4], cw[2], g[2], tau[2], back[2], f[2];
        double t_fd, t_m;
        random_configuration(m, th);
        w[0] = uniform(-4, 4);
        w[1] = uniform(-4, 4);
        al[0] = uniform(-30, 30);
        al[1] = uniform(-30, 30);
        fb_dynamics_terms(m, th, w, mm, cw, g);

        CHECK_CLOSE(mm[1], mm[2], 1e-15, "M symmetric");
        CHECK(mm[0] > 0 && mm[0] * mm[3] - mm[1] * mm[2] > 0, "M positive definite");

        t_m = 0.5 * (w[0] * (mm[0] * w[0] + mm[1] * w[1]) + w[1] * (mm[2] * w[0] + mm[3] * w[1]));
        t_fd = kinetic_fd(m, th, w);
        CHECK_CLOSE(t_m, t_fd, 1e-7 * (1 + t_fd), "w'Mw/2 vs kinetic energy of the bodies");

        for (i = 0; i < 2; ++i) {
            double tp[2] = {th[0], th[1]}, tm[2] = {th[0], th[1]};
            tp[i] += H;
            tm[i] -= H;
            CHECK_CLOSE(g[i], (potential(m, tp) - potential(m, tm)) / (2 * H), 1e-7, "g = dU/dq");
        }

        /* Lagrange: C w = (dM/dt) w - 1/2 [w' dM/dq_i w]_i */
        {
            double tp[2] = {th[0] + H * w[0], th[1] + H * w[1]}, tm[2] = {th[0] - H * w[0], th[1] - H * w[1]};
            double mp[4], mn[4], dmq[2][4], c2[2], g2[2], zero[2] = {0, 0};
            fb_dynamics_terms(m, tp, zero, mp, c2, g2);
            fb_dynamics_terms(m, tm, zero, mn, c2, g2);
            for (i = 0; i < 2; ++i) {
                double q_p[2] = {th[0], th[1]}, q_m[2] = {th[0], th[1]}, a[4], b[4];
                q_p[i] += H;
                q_m[i] -= H;
                fb_dynamics_terms(m, q_p, zero, a, c2, g2);
                fb_dynamics_terms(m, q_m, zero, b, c2, g2);
                for (j = 0; j < 4; ++j) dmq[i][j] = (a[j] - b[j]) / (2 * H);
            }
            for (i = 0; i < 2; ++i) {
                double mdot_w = ((mp[2 * i] - mn[2 * i]) * w[0] + (mp[2 * i + 1] - mn[2 * i + 1]) * w[1]) / (2 * H);
                double quad = w[0] * (dmq[i][0] * w[0] + dmq[i][1] * w[1]) + w[1] * (dmq[i][2] * w[0] + dmq[i][3] * w[1]);
                CHECK_CLOSE(cw[i], mdot_w - 0.5 * quad, 1e-6 * (1 + fabs(cw[i])), "Cw (Lagrange)");
            }
        }

        fb_inverse_dynamics(m, th, w, al, tau);
        fb_forward_dynamics(m, th, w, tau, back);
        CHECK_CLOSE(back[0], al[0], 1e-9 * (1 + fabs(al[0])), "FD(ID(alpha))[0]");
        CHECK_CLOSE(back[1], al[1], 1e-9 * (1 + fabs(al[1])), "FD(ID(alpha))[1]");

        fb_friction_torque(&m->act, w, f);
        for (i = 0; i < 2; ++i) {
            const fb_actuators *a = &m->act;
            double x = w[i] / a->stribeck_velocity[i];
            double want = a->viscous[i] * w[i]
                          + (a->coulomb[i] + a->stribeck_static[i] * exp(-x * x)) * tanh(w[i] / a->coulomb_smoothing[i]);
            double neg[2] = {-w[0], -w[1]}, fn[2];
            CHECK_CLOSE(f[i], want, 1e-15, "friction formula");
            CHECK(f[i] * w[i] >= 0, "friction dissipates");
            fb_friction_torque(a, neg, fn);
            CHECK_CLOSE(fn[i], -f[i], 0.0, "friction is odd");
            CHECK_CLOSE(tau[i], (mm[2 * i] * al[0] + mm[2 * i + 1] * al[1]) + cw[i] + g[i] + f[i], 1e-14, "ID sum");
        }
    }

    /* the simulated plant conserves energy without friction and torque (RK4, 1 s) */
    {
        fb_model free = *m;
        fb_plant p;
        double th0[2], w0[2] = {0.5, -0.3}, tau[2] = {0, 0}, e0, e1;
        int k;
        memset(free.act.viscous, 0, sizeof free.act.viscous);
        memset(free.act.coulomb, 0, sizeof free.act.coulomb);
        memset(free.act.stribeck_static, 0, sizeof free.act.stribeck_static);
        random_configuration(&free, th0);
        fb_plant_init(&p, &free, FB_INTEGRATOR_RK4, 4, th0, w0);
        e0 = energy(&free, p.theta, p.omega);
        for (k = 0; k < 200; ++k) fb_plant_step(&p, tau, 1e-3);
        e1 = energy(&free, p.theta, p.omega);
        CHECK_CLOSE(e1, e0, 1e-9, "energy conserved by the RK4 plant");
        /* with friction it decreases */
        fb_plant_init(&p, m, FB_INTEGRATOR_EULER, 10, th0, w0);
        for (k = 0; k < 200; ++k) fb_plant_step(&p, tau, 1e-3);
        if (m->act.viscous[0] > 0) CHECK(energy(m, p.theta, p.omega) < e0, "friction dissipates energy");
    }
}

int main(int argc, char **argv)
{
    fb_gain_file gf;
    fb_model variant;
    if (argc < 2) return 2;
    gf = load_or_die(argv[1]);
    check_model(&gf.model);
    variant = gf.model;
    variant.payload_mass = 0.25;
    variant.com_angle[0] = 0.1;
    variant.com_angle[1] = -0.2;
    variant.com_angle[2] = 0.3;
    variant.com_angle[3] = -0.05;
    variant.act.armature[0] = 0.0149;
    variant.act.armature[1] = 0.012;
    variant.act.viscous[0] = 0.02;
    variant.act.stribeck_static[1] = 0.01;
    check_model(&variant);
    return check_report("test_dynamics");
}
