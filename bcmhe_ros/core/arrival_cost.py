"""The distributed block-diagonal EKF that gives the arrival-cost weights (section IV-C).

Pi is kept block diagonal: one 3x3 state block Pi_zz and one 2x2 block Pi_jj per landmark.
One call advances it from tick k-1 to tick k:

1. block-coordinate prediction of Pi_zz through the m odometry sub-steps (landmark blocks
   unchanged), Models.predict (docs/design.md T1-T2);
2. landmark correction ``eq:dist_param_update_1``-``eq:dist_param_update_2`` of every
   landmark seen at k, with S_j = H_j Pi_jj H_j^T + R_vis + H_z Pi+_zz H_z^T (T3);
3. state correction with the landmarks just corrected, over the landmarks seen at k only
   (T4-T5). S is block diagonal, so the update is written in information form
   Pi_zz = (Pi+^-1 + sum_j H_z,j^T S_j^-1 H_z,j)^-1, algebraically equal to the paper's
   Pi+ - K_z H_z Pi+ but O(M) instead of a 2M x 2M inverse.

Landmark covariances use the Joseph form (I-KH) P (I-KH)^T + K R' K^T: equal to the
paper's P - K H P for the optimal gain and it keeps every block symmetric positive definite.
"""
from __future__ import annotations

import numpy as np

from .models import Models


def _sym(P):
    return 0.5 * (P + np.swapaxes(P, -1, -2))


class ArrivalCost:
    """The block-diagonal EKF covariance recursion (means come from the MHE, not the EKF)."""

    def __init__(self, models: Models, R_vis: np.ndarray, Q_odo: np.ndarray):
        self.models = models
        self.R_vis = np.asarray(R_vis, float)
        self.Q_odo = np.asarray(Q_odo, float)

    def predict(self, z_hat, P_zz, W):
        """z^+_k and Pi^+_zz,k from z_hat_{k-1}, Pi_zz,k-1 and the m wheel-speed samples W (m,2)."""
        z_plus, P_plus = self.models.predict_np(z_hat, P_zz, W, self.Q_odo)
        return z_plus, _sym(P_plus)

    def _jacobians(self, z, L):
        """H_z (n,2,3) and H_l (n,2,2) of eq:bearing at pose z for landmark positions L (n,2)."""
        _, Hz, Hl = self.models.h_jac_batch(z, L)
        return Hz, Hl

    def correct_landmarks(self, z_plus, P_plus, L, P_ll):
        """Corrected landmark blocks Pi_jj,k for the seen landmarks at L (n,2) with blocks P_ll."""
        if L.shape[0] == 0:
            return P_ll.copy()
        Hz, Hl = self._jacobians(z_plus, L)
        Rp = self.R_vis + Hz @ P_plus @ np.swapaxes(Hz, 1, 2)       # R_vis + H_z Pi+ H_z^T
        S = Hl @ P_ll @ np.swapaxes(Hl, 1, 2) + Rp
        K = P_ll @ np.swapaxes(Hl, 1, 2) @ np.linalg.inv(S)
        IKH = np.eye(2) - K @ Hl
        P_new = IKH @ P_ll @ np.swapaxes(IKH, 1, 2) + K @ Rp @ np.swapaxes(K, 1, 2)
        return _sym(P_new)

    def correct_state(self, z_plus, P_plus, L, P_ll):
        """Corrected Pi_zz,k from Pi^+_zz with the seen landmarks at L (n,2), blocks P_ll."""
        if L.shape[0] == 0:
            return P_plus.copy()
        Hz, Hl = self._jacobians(z_plus, L)
        S = self.R_vis + Hl @ P_ll @ np.swapaxes(Hl, 1, 2)           # R_vis + H_l Pi_ll H_l^T
        info = np.linalg.inv(P_plus) + np.einsum("nai,nab,nbj->ij", Hz, np.linalg.inv(S), Hz)
        return _sym(np.linalg.inv(_sym(info)))
