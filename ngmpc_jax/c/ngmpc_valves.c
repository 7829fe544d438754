/* ngmpc_valves.c: the sign-to-valve mapping of ngmpc_jax.realtime.valve_duties (ngmpc_valves.h). */
#include <math.h>
#include <stdint.h>
#include <string.h>
#include "ngmpc_valves.h"

/* Finite, by the bit pattern (immune to -ffast-math), as in ngmpc_controller.c. */
static int finite_bits(ngmpc_real x)
{
#ifdef NGMPC_SINGLE
    uint32_t w;
    memcpy(&w, &x, sizeof w);
    return ((w >> 23) & 0xffu) != 0xffu;
#else
    uint64_t w;
    memcpy(&w, &x, sizeof w);
    return ((w >> 52) & 0x7ffu) != 0x7ffu;
#endif
}

/* Round to the nearest integer, ties to even (Python's round), for 0 <= x <= 255. */
static int round_half_even(ngmpc_real x)
{
    int n = (int)x;                 /* floor, x >= 0 */
    ngmpc_real f = x - (ngmpc_real)n;
    if (f > (ngmpc_real)0.5) return n + 1;
    if (f < (ngmpc_real)0.5) return n;
    return (n % 2 == 0) ? n : n + 1;
}

int ngmpc_valve_duties(ngmpc_real u_pwm, ngmpc_real u_max, unsigned char *valve1, unsigned char *valve2)
{
    ngmpc_real x;
    int duty;
    *valve1 = 0;
    *valve2 = 0;
    if (!finite_bits(u_pwm) || !finite_bits(u_max) || !(u_max > 0)) return NGMPC_VALVES_INVALID;
    x = (u_pwm < 0 ? -u_pwm : u_pwm) * (ngmpc_real)255 / u_max;
    if (!finite_bits(x)) x = 255;   /* |u| * 255 overflowed: far beyond u_max */
    if (x > 255) x = 255;
    duty = round_half_even(x);
    if (u_pwm > 0) *valve1 = (unsigned char)duty;
    else *valve2 = (unsigned char)duty;
    return NGMPC_VALVES_OK;
}
