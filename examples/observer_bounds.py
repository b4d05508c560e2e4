"""An extended state observer and its error bound on a ramp disturbance (Lemma 1).

Run: python examples/observer_bounds.py
"""

from shields import DiscreteESO, disturbance_error_bound, eso_error_schedule, eso_gains

T, w, l_f = 0.01, 20.0, 0.5  # period [s], bandwidth [rad/s], |df/dt| bound
eso = DiscreteESO(r=1, omega_c=w, T=T, discretization="zoh")
z, f = 0.0, 0.0  # a chain z' = f with a ramp disturbance f = l_f t
eso.reset(y0=z, f0=0.0)
errors = []
for _ in range(500):
    errors.append(abs(f - eso.fhat))  # the estimate used at this step
    eso.update(z)  # absorb the measurement, predict the next step
    z += T * f  # the exact hold step of z' = f with f held over the period
    f += l_f * T
gains = eso_gains(r=1, omega_c=w, T=T)
bound = eso_error_schedule(gains, rate=l_f).steady[-1]
print(f"largest late error {max(errors[200:]):.5f} <= bound {bound:.5f}")
print(f"Lemma 1 (Euler form, eq_add2): gamma = {disturbance_error_bound(1, w, T, l_f):.5f}")
assert max(errors[200:]) <= bound * (1 + 1e-9)
