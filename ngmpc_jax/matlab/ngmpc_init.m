function s = ngmpc_init(g)
%NGMPC_INIT  State of the NG-CMPC controller at rest (ngmpc-jax; docs/gain-file.md, docs/deploy.md).
%   s = ngmpc_init(g) with g the struct of ngmpc_gains.m (run ngmpc_gains; g = ngmpc;):
%   zero observer state, u(-1) = 0, last valid reference 0 mm; as the C's ngmpc_init.
s = struct();
s.xhat = zeros(size(g.A, 1), 1);   % observer estimate of [dxp(k); y(k)]
s.u_prev = 0;                      % u(k-1), PWM counts
s.r_last = 0;                      % last valid reference, mm
s.status = 0;                      % status bits of the last step (1 y invalid, 2 r invalid, 4 r clamped, 8 QP cut)
s.qp_iterations = 0;               % QP iterations of the last step
end
