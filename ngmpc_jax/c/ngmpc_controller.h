/* ngmpc_controller.h: the NG-CMPC real-time step of ngmpc-jax (C99, no heap, fixed sizes).
 *
 * The controller's numbers come from ngmpc_gains.h and ngmpc_gains.inc, which `ngmpc export`
 * generates from a verified gain file; this file and ngmpc_controller.c are the same for
 * every controller. Loop semantics, input checks and the QP: docs/gain-file.md.
 *
 * Units: y and r in mm, u in PWM counts; one ngmpc_step call per sample.
 * Precision: ngmpc_real is double; compile with -DNGMPC_SINGLE for float (microcontrollers
 * without a double-precision FPU; the tolerance is measured in docs/gain-file.md).
 */
#ifndef NGMPC_CONTROLLER_H
#define NGMPC_CONTROLLER_H

#ifdef NGMPC_SINGLE
typedef float ngmpc_real;
#else
typedef double ngmpc_real;
#endif

#include "ngmpc_gains.h"   /* NGMPC_NA, NGMPC_NL, NGMPC_NC, NGMPC_NP, ... */

/* Status bits of the last step (ngmpc_state.status). */
#define NGMPC_Y_INVALID 1  /* y not finite or outside [y_min, y_max]: valves shut, observer on its model */
#define NGMPC_R_INVALID 2  /* r not finite: the last valid reference was used */
#define NGMPC_R_CLAMPED 4  /* r outside [r_min, r_max]: clamped */
#define NGMPC_QP_CUT 8     /* the QP stopped at its iteration limit (u is still within its limits) */

typedef struct {
    ngmpc_real xhat[NGMPC_NA];  /* observer estimate of [dxp(k); y(k)] */
    ngmpc_real u_prev;          /* u(k-1), PWM counts */
    ngmpc_real r_last;          /* last valid reference, mm */
    int status;                 /* status bits of the last step */
    int qp_iterations;          /* QP iterations of the last step (0: unconstrained optimum feasible) */
} ngmpc_state;

/* Zero observer state, u(-1) = 0, last valid reference 0 mm. */
void ngmpc_init(ngmpc_state *s);

/* One sample: measurement y(k) and reference r (mm) -> valve command u(k) (PWM counts).
 * Always finite and within [u_min, u_max], whatever y and r are. */
ngmpc_real ngmpc_step(ngmpc_state *s, ngmpc_real y_mm, ngmpc_real r_mm);

#endif /* NGMPC_CONTROLLER_H */
