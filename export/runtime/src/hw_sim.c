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
    s->read_at = s->time;
    if (s->truth && s->truth_rows < s->truth_capacity) {
        double *row = s->truth + 5 * s->truth_rows++;
        row[0] = s->time;
        row[1] = s->plant.theta[0];
        row[2] = s->plant.theta[1];
        row[3] = s->plant.omega[0];
        row[4] = s->plant.omega[1];
    }
    if (s->faults.freeze_encoder_at < 0 || k <= s->faults.freeze_encoder_at) {
        s->frozen[0] = s->plant.theta[0];
        s->frozen[1] = s->plant.theta[1];
    }
    theta[0] = s->frozen[0];
    theta[1] = s->frozen[1];
    return k == s->faults.lose_encoder_at ? FB_HW_ENCODER_LOST : FB_HW_OK;
}

static int from(long at, long k) { return at >= 0 && k >= at; }

static fb_hw_status sim_write(void *ctx, const double tau[2])
{
    fb_sim_backend *s = (fb_sim_backend *)ctx;
    if (from(s->faults.fail_torque_write_at, s->reads - 1)) return FB_HW_ERROR;
    s->tau[0] = tau[0];
    s->tau[1] = tau[1];
    return FB_HW_OK;
}

static double sim_read_time(void *ctx) { return ((fb_sim_backend *)ctx)->read_at; }

static void sim_advance(void *ctx, double dt)
{
    fb_sim_backend *s = (fb_sim_backend *)ctx;
    long k = s->reads - 1, periods = 1, i;
    if (from(s->faults.miss_deadlines_at, k) && k < s->faults.miss_deadlines_at + s->faults.miss_deadlines)
        periods = 2;
    for (i = 0; i < periods; ++i) {
        if (from(s->faults.block_at, k)) {
            s->plant.omega[0] = s->plant.omega[1] = 0.0; /* held by the obstacle */
        } else {
            fb_plant_step(&s->plant, s->tau, dt);
        }
        s->periods++;
        s->time = (double)s->periods / s->rate_hz; /* as trajectories.ticks */
    }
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
    long cap = sim->truth_capacity;
    fb_sim_faults faults = sim->faults;
    memset(sim, 0, sizeof *sim);
    sim->truth = truth;
    sim->truth_capacity = cap;
    sim->faults = faults;
    sim->rate_hz = rate_hz;
    fb_plant_init(&sim->plant, plant_params, integrator, substeps, theta0, omega0);
    hw->name = "sim";
    hw->ctx = sim;
    hw->read_encoders = sim_read;
    hw->write_torques = sim_write;
    hw->advance = sim_advance;
    hw->read_time = sim_read_time;
    hw->close = sim_close;
}
