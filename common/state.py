"""The layout of a vehicle's state ξ = [x ẋ y ẏ z ż φ φ̇ θ θ̇ ψ ψ̇] (m, m/s, rad, rad/s; world frame ENU, z up):
the one definition of what the plant integrates, the OCP predicts and every message on the wire carries."""

NX = 12
POS = (0, 2, 4)  # indices of x, y, z in ξ
VEL = (1, 3, 5)  # indices of ẋ, ẏ, ż in ξ
ANG = (6, 8, 10)  # φ, θ, ψ
RATES = (7, 9, 11)  # φ̇, θ̇, ψ̇
