/* ngmpc_valves.h: the valve command u (PWM counts) -> the two valves' 8-bit PWM duties.
 *
 * The same mapping as ngmpc_jax.realtime.valve_duties (tested against it, docs/deploy.md):
 * u > 0 extends the rod through valve 1, u < 0 retracts it through valve 2, the other valve is
 * off; the duty is |u| * 255 / u_max rounded to the nearest count (ties to even, as Python's
 * round) and limited to [0, 255].
 *
 * Not finite u, or u_max not finite or <= 0: both valves off and the return value is
 * NGMPC_VALVES_INVALID (Python raises ValueError for a non-finite u instead). ngmpc_step never
 * returns such a u; the check guards a caller's own arithmetic.
 */
#ifndef NGMPC_VALVES_H
#define NGMPC_VALVES_H

#include "ngmpc_controller.h"   /* ngmpc_real */

#define NGMPC_VALVES_OK 0
#define NGMPC_VALVES_INVALID (-1)

/* Duties of valve 1 (extend) and valve 2 (retract), each in [0, 255]. u_max is the full-scale
 * command, the one that maps to a duty of 255: 255 for the 8-bit PWM, where u in counts is the
 * duty (the gain file's mpc.u_max limits u and is not a scale). Returns NGMPC_VALVES_OK or
 * NGMPC_VALVES_INVALID (then both duties are 0). */
int ngmpc_valve_duties(ngmpc_real u_pwm, ngmpc_real u_max, unsigned char *valve1, unsigned char *valve2);

#endif /* NGMPC_VALVES_H */
