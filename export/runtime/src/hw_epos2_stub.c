/* Back end 2 of the hardware interface: the paper's PC-104 with two Maxon EPOS2 24/2 amplifiers
 * (current mode) and an incremental encoder card. THIS IS A STUB: it documents where the vendor
 * calls go and refuses to open, so `fivebar-rt run --backend epos2` stops with a clear message
 * instead of pretending to drive a robot. To bring it up on the robot:
 *
 *   open:   h = VCS_OpenDevice("EPOS2", "MAXON SERIAL V2", "USB", device, &err);   (or CANopen)
 *           for node in (2, 5): VCS_ClearFault(h, node, &err);
 *                               VCS_SetOperationMode(h, node, OMD_CURRENT_MODE, &err);
 *                               VCS_SetEnableState(h, node, &err);
 *           zero the encoder card's counters at the reference pose (theta2 = 0, theta5 = pi).
 *   read:   counts_j = 32-bit quadrature counter of joint j on the encoder card (or
 *           VCS_GetPositionIs(h, node, &counts, &err)); theta_j = theta0_j +
 *           counts_j * 2 pi / encoder_counts_j, with encoder_counts = 2000 * 66 = 132000 per
 *           joint revolution; a read error, a counter-card status fault or a CAN timeout
 *           returns FB_HW_ENCODER_LOST (the controller then latches its safe state).
 *   write:  current_j [A] = tau_j / (torque_constant_j * gear_ratio_j * efficiency_j)
 *           (ActuatorParams.torque_to_current); VCS_SetCurrentMust(h, node, (short)(1000 *
 *           current_j), &err) in mA, clipped to the EPOS2 24/2 limit (2 A continuous).
 *   close:  VCS_SetCurrentMust(h, node, 0, &err); VCS_SetDisableState(h, node, &err);
 *           VCS_CloseDevice(h, &err).
 * The time of these calls counts in the tick: keep them below ~300 us for a 1 kHz loop. */
#include <stdio.h>

#include "fivebar/rt.h"

fb_hw_status fb_hw_epos2_open(fb_hw *hw, const char *device, char *message, unsigned long cap)
{
    (void)hw;
    snprintf(message, cap,
             "the EPOS2 back end is a stub (src/hw_epos2_stub.c documents the vendor calls to "
             "add); device '%s' not opened",
             device ? device : "");
    return FB_HW_UNAVAILABLE;
}
