function [u, s] = ngmpc_step(s, g, y_mm, r_mm)
%NGMPC_STEP  One sample of the NG-CMPC controller (ngmpc-jax): measurement y(k), reference r (mm)
%   -> valve command u(k) (PWM counts), and the new state.
%
%   [u, s] = ngmpc_step(s, g, y_mm, r_mm), with s from ngmpc_init(g, y0_mm, u0_pwm) and g the struct of
%   ngmpc_gains.m. The loop semantics, input checks and status bits of docs/gain-file.md, and for
%   n_constrained > 1 the dual active-set QP of ngmpc_jax/dual_qp.py in the same order of
%   operations, so it reproduces the gain file's test vectors to round-off (tested to 1e-9 under
%   GNU Octave). u is always finite and inside [u_min, u_max]. s.status after the step:
%   1 y invalid (valves shut, observer on its model), 2 r not finite (last valid r used),
%   4 r clamped to [r_min, r_max], 8 the QP stopped at its iteration limit.
%   Anti-hunting options (docs/gain-file.md; g.deadband 0 off, 1 hold, 2 freeze; g.friction_comp):
%   in the band |e| < g.deadband_mm, hold sets du = 0 and freeze the error state to 0; with
%   friction_comp the command sent is clip(u + g.u_comp_pwm sign(-e)) outside the band.
status = 0;
if isfinite(r_mm)
    r_in = r_mm;
else
    r_in = s.r_last;
    status = bitor(status, 2);
end
r_c = min(max(r_in, g.r_min), g.r_max);
if r_c ~= r_in
    status = bitor(status, 4);
end
y_ok = isfinite(y_mm) && y_mm >= g.y_min && y_mm <= g.y_max;
lo = g.u_min - s.u_prev;
hi = g.u_max - s.u_prev;
if ~isempty(g.du_min), lo = max(lo, g.du_min); end
if ~isempty(g.du_max), hi = min(hi, g.du_max); end
s.qp_iterations = 0;
na = numel(s.xhat);
e = s.xhat(na) - r_c;
in_band = isfield(g, 'deadband') && g.deadband ~= 0 && abs(e) < g.deadband_mm;
if y_ok
    xs = s.xhat;
    xs(na) = cosh(g.k * min(max(e, -g.e_max), g.e_max)) * e;
    if in_band && g.deadband == 2, xs(na) = 0; end   % freeze: the integral action stops in the band
    if g.n_constrained == 1
        du = -(g.K_mpc * xs);   % the clip below makes it the exact QP optimum
    else
        [l, h] = row_bounds(g, s.u_prev);
        [z, done, it] = dual_qp(g, -(g.qp_Kz * xs), l, h);
        s.qp_iterations = it;
        if ~done, status = bitor(status, 8); end
        du = g.qp_c' * z;
    end
    if ~isfinite(du), du = 0; end
    if in_band && g.deadband == 1, du = 0; end        % hold: the command is held in the band
    innovation = y_mm - s.xhat(na);
else
    status = bitor(status, 1);
    du = -s.u_prev;   % a sensor fault shuts the valves, as fast as the rate limits allow
    innovation = 0;
end
du = min(max(du, lo), hi);
u_raw = s.u_prev + du;
u = min(max(u_raw, g.u_min), g.u_max);
if u ~= u_raw, du = u - s.u_prev; end
xn = g.A * s.xhat + g.B * du + g.K_obs * innovation;
if all(isfinite(xn)), s.xhat = xn; end
s.u_prev = u;
s.r_last = r_c;
s.status = status;
if isfield(g, 'friction_comp') && g.friction_comp
    c = 0;
    if ~in_band && y_ok, c = g.u_comp_pwm * ((e < 0) - (e > 0)); end
    u_out = min(max(u + c, g.u_min), g.u_max);
    s.c_last = u_out - u;
    u = u_out;
end
end

function [l, h] = row_bounds(g, u_prev)
% Bounds of the QP rows: m amplitude rows, then m-1 rate rows with rate limits (dual_qp.row_bounds).
m = g.n_constrained;
l = repmat(g.u_min - u_prev, m, 1);
h = repmat(g.u_max - u_prev, m, 1);
if isempty(g.du_min) && isempty(g.du_max), return; end
d_lo = -Inf; d_hi = Inf;
if ~isempty(g.du_min), d_lo = g.du_min; end
if ~isempty(g.du_max), d_hi = g.du_max; end
l(1) = max(l(1), d_lo);
h(1) = min(h(1), d_hi);
l = [l; repmat(d_lo, m - 1, 1)];
h = [h; repmat(d_hi, m - 1, 1)];
end

function [z, done, it] = dual_qp(g, zu, l, h)
% Goldfarb-Idnani dual active-set projection of zu onto {z : l <= Ghat z .* nu <= h}, then the
% polish (ngmpc_jax/dual_qp.py, docs/gain-file.md). Slots hold one-sided constraint indices
% (1..P upper bounds, P+1..2P lower bounds), 0 for a free slot.
Ghat = g.qp_Ghat; nu = g.qp_nu(:);
[P, N] = size(Ghat);
live = nu > 0;
nun = nu; nun(~live) = 1;
bnd = [h; -l];
b = [h ./ nun; -l ./ nun];
sgn = [ones(P, 1); -ones(P, 1)];
rows = [(1:P)'; (1:P)'];
valid = [live & isfinite(h); live & isfinite(l)];
nu2 = [nu; nu];
absb = abs(bnd); absb(~valid) = 0;
z = zu;
slots = zeros(N, 1);
u = zeros(N, 1);
p = 0; u_p = 0; it = 0; done = false;
skip = false(2 * P, 1);
while true
    Gz = Ghat * z;
    sv = sgn .* Gz(rows) - b;
    v = nu2 .* sv;
    mag = abs(Ghat) * (abs(z) + abs(zu));
    tau = g.qp_tol_factor * eps * (nu2 .* mag(rows) + absb);
    if p == 0
        cand = valid & (v > tau) & ~skip;
        cand(slots(slots > 0)) = false;
        if ~any(cand), done = true; break; end
        score = sv; score(~cand) = -Inf;
        [~, p] = max(score);   % the first of equal violations
        u_p = 0;
    end
    if it >= g.qp_max_iterations, break; end
    active = slots > 0;
    normals = active_normals(Ghat, sgn, rows, slots);
    n_p = sgn(p) * Ghat(rows(p), :)';
    [Q, R] = qr_mgs(normals, active);
    w = Q' * n_p;
    d = n_p - Q * w;
    d = d - Q * (Q' * d);
    r = back_sub(R, w, active);
    t1 = Inf; k = 0;
    for i = 1:N
        if active(i) && r(i) > 0 && u(i) / r(i) < t1
            t1 = u(i) / r(i); k = i;
        end
    end
    dd = d' * d;
    if sqrt(dd) > g.qp_dep_factor * eps, t2 = sv(p) / dd; else, t2 = Inf; end
    t = min(t1, t2);
    it = it + 1;
    if ~isfinite(t)   % the active constraints imply p: its violation is round-off
        skip(p) = true; p = 0;
        continue;
    end
    skip(:) = false;
    if isfinite(t2), z = z - t * d; end
    u(active) = u(active) - t * r(active);
    u(~active) = 0;
    u_p = u_p + t;
    if t2 <= t1
        free = find(~active, 1);
        slots(free) = p; u(free) = u_p; p = 0;
    else
        slots(k) = 0; u(k) = 0;
    end
end
active = slots > 0;
if any(active)
    normals = active_normals(Ghat, sgn, rows, slots);
    bs = zeros(N, 1);
    bs(active) = b(slots(active));
    [Q, R] = qr_mgs(normals, active);
    z = zu - Q * (Q' * zu) + Q * forward_t(R, bs, active);
end
end

function normals = active_normals(Ghat, sgn, rows, slots)
N = numel(slots);
normals = zeros(N, N);
for i = 1:N
    if slots(i) > 0, normals(:, i) = sgn(slots(i)) * Ghat(rows(slots(i)), :)'; end
end
end

function [Q, R] = qr_mgs(normals, active)
% Modified Gram-Schmidt, twice, over the active slots (Q columns zero and R(i,i) = 1 for free slots).
[N, S] = size(normals);
Q = zeros(N, S);
R = eye(S);
for i = 1:S
    if ~active(i), continue; end
    v = normals(:, i);
    for rep = 1:2
        for j = 1:i - 1
            c = Q(:, j)' * v;
            R(j, i) = R(j, i) + c;
            v = v - c * Q(:, j);
        end
    end
    R(i, i) = sqrt(v' * v);
    Q(:, i) = v / R(i, i);
end
end

function x = back_sub(R, w, active)
S = numel(w);
x = zeros(S, 1);
for i = S:-1:1
    if active(i), x(i) = (w(i) - R(i, i + 1:S) * x(i + 1:S)) / R(i, i); end
end
end

function x = forward_t(R, b, active)
S = numel(b);
x = zeros(S, 1);
for i = 1:S
    if active(i), x(i) = (b(i) - R(1:i - 1, i)' * x(1:i - 1)) / R(i, i); end
end
end
