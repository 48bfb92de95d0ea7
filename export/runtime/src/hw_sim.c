/* Back end 1 of the hardware interface: the simulated robot. The plant (fb_plant, the same
 * integrator as fivebar_jax.sim.plants.analytic.AnalyticPlant) holds the last torque written over
 * the tick; the loop's advance() call integrates it. Readings are the plant's true angles: the
 * controller quantises them to encoder counts as on the robot. */
#include <string.h>

#include "fivebar/rt.h"

static fb_hw_status sim_read(void *ctx, double theta[2])
{
    fb_sim_backend *s = (fb_sim_backend *)ctx;
    long k = s->reads++;
    if (s->truth && s->truth_rows < s->truth_capacity) {
        double *row = s->truth + 5 * s->truth_rows++;
        row[0] = (double)k / s->rate_hz;
        row[1] = s->plant.theta[0];
        row[2] = s->plant.theta[1];
        row[3] = s->plant.omega[0];
        row[4] = s->plant.omega[1];
    }
    theta[0] = s->plant.theta[0];
    theta[1] = s->plant.theta[1];
    return k == s->lose_encoder_at ? FB_HW_ENCODER_LOST : FB_HW_OK;
}

static fb_hw_status sim_write(void *ctx, const double tau[2])
{
    fb_sim_backend *s = (fb_sim_backend *)ctx;
    s->tau[0] = tau[0];
    s->tau[1] = tau[1];
    return FB_HW_OK;
}

static void sim_advance(void *ctx, double dt)
{
    fb_sim_backend *s = (fb_sim_backend *)ctx;
    fb_plant_step(&s->plant, s->tau, dt);
}

static void sim_close(void *ctx)
{
    fb_sim_backend *s = (fb_sim_backend *)ctx;
    s->tau[0] = 0.0;
    s->tau[1] = 0.0;
}

void fb_hw_sim_open(fb_hw *hw, fb_sim_backend *sim, const fb_model *plant_params,
                    fb_integrator integrator, int substeps, const double theta0[2],
                    const double omega0[2], double rate_hz)
{
    double *truth = sim->truth;
    long cap = sim->truth_capacity, lose = sim->lose_encoder_at;
    memset(sim, 0, sizeof *sim);
    sim->truth = truth;
    sim->truth_capacity = cap;
    sim->lose_encoder_at = lose;
    sim->rate_hz = rate_hz;
    fb_plant_init(&sim->plant, plant_params, integrator, substeps, theta0, omega0);
    hw->name = "sim";
    hw->ctx = sim;
    hw->read_encoders = sim_read;
    hw->write_torques = sim_write;
    hw->advance = sim_advance;
    hw->close = sim_close;
}
