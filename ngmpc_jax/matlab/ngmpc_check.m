function [worst, u, status] = ngmpc_check(gains_json)
%NGMPC_CHECK  Replay a gain file's test vectors through ngmpc_init / ngmpc_step (MATLAB R2016b+ or
%   GNU Octave 7+, for jsondecode) and print the worst |u - u_ref| and the status mismatches.
%   [worst, u, status] = ngmpc_check('gains.json'), in the exported folder (ngmpc_gains.m, which
%   must hold the same gain file's numbers, builds the struct).
if nargin < 1, gains_json = 'gains.json'; end
ngmpc_gains;   % defines the struct ngmpc
g = ngmpc;
doc = jsondecode(fileread(gains_json));
tv = doc.test_vectors;
if ~strcmp(doc.sha256, g.sha256)
    error('ngmpc_check: %s (sha256 %s) is not the gain file of ngmpc_gains.m (%s)', gains_json, doc.sha256, g.sha256);
end
T = numel(tv.u_pwm);
u = zeros(T, 1); status = zeros(T, 1); its = 0;
s = ngmpc_init(g);
for k = 1:T
    [u(k), s] = ngmpc_step(s, g, tv.y_mm(k), tv.r_mm(k));
    status(k) = s.status;
    its = max(its, s.qp_iterations);
end
worst = max(abs(u - tv.u_pwm(:)));
bad = sum(status ~= tv.status(:));
fprintf('ngmpc_check: %d test samples, worst |u - u_ref| %.3g PWM counts, %d status bits differ, max QP iterations %d\n', ...
        T, worst, bad, its);
end
