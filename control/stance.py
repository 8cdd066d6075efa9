"""The crawl's stance and footing tracker: which stance feet have ground, the seat that lowers a
foot that lost it, the feet to re-place by a reflex step, and the measured COM margin.

It reads the foot contacts and the measured feet (body frame) each tick and keeps, per leg, when
it last felt ground and when it last did not, whether it is lost (being seated) and how far its
setpoint went down.
"""
from __future__ import annotations

import numpy as np

from control.body import support_margin
from control.crawl_params import CrawlParams
from firmware_iface.messages import N_LEGS


class StanceTracker:
    """Footing of the four feet. `feet_meas` is the crawl's measured-feet buffer (body frame,
    (4, 3), rewritten in place every tick); `com_k` maps the feet's sum to the body-frame COM."""

    def __init__(self, params: CrawlParams, feet_meas: np.ndarray, com_k: float):
        self.p = params
        self._feet_meas = feet_meas
        self._com_k = com_k
        self.est = None                                # the estimator, once the walk begins
        self._no_contact_t = np.full(N_LEGS, -np.inf)  # last tick each foot felt no ground
        self._contact_t = np.zeros(N_LEGS)             # last tick each foot felt ground
        self.lost = np.zeros(N_LEGS, dtype=bool)       # stance feet without ground, being seated
        self.seat_dz = np.zeros(N_LEGS)                # how far each is lowered
        self._t_prev: float | None = None
        self.lost_feet = 0                             # times a stance foot lost its ground

    def sense(self, contact: np.ndarray, t: float) -> None:
        """This tick's foot contacts."""
        self._no_contact_t[~contact] = t
        self._contact_t[contact] = t

    def seat(self, stance: np.ndarray, contact: np.ndarray, t: float, unloading_leg: int | None,
             reflex_leg: int | None) -> list[int]:
        """A stance foot that lost the ground (slid off a rim, or the body rocked off it) no
        longer anchors the odometry, and its setpoint goes down until it feels ground again; the
        legs that found it again are returned, to be re-anchored there. The leg unloading for its
        swing (`unloading_leg`) is left alone."""
        p = self.p
        dt = t - self._t_prev if self._t_prev is not None else 0.0
        self._t_prev = t
        found: list[int] = []
        if not self.lost.any() and (t - self._contact_t[stance] < p.seat_after_s).all():
            return found                 # every stance foot on the ground: the usual tick
        for j in range(N_LEGS):
            if not stance[j] or j == unloading_leg:
                self.lost[j] = False
                if not stance[j] or j != reflex_leg:
                    self.seat_dz[j] = 0.0     # a reflex swing starts where the foot was lowered to
                continue
            if self.lost[j]:
                if contact[j]:
                    found.append(j)
                    self.lost[j] = False
                    self.seat_dz[j] = 0.0
                else:
                    self.seat_dz[j] = min(self.seat_dz[j] + p.seat_speed_m_s * dt, p.seat_depth_m)
            elif t - self._contact_t[j] >= p.seat_after_s:
                self.lost[j] = True
                self.lost_feet += 1
        return found

    # -- questions ----------------------------------------------------------------------------------
    def grounded_for(self, leg: int, t: float) -> bool:
        """The foot has felt ground without a break for the last stance_contact_s."""
        return bool(t - self._no_contact_t[leg] >= self.p.stance_contact_s)

    def all_grounded(self, legs, t: float) -> bool:
        return bool((t - self._no_contact_t[legs] >= self.p.stance_contact_s).all())

    def lost_support(self, swing_leg: int) -> bool:
        """A foot of swing_leg's support triangle is without ground."""
        lost = self.lost
        return bool(lost[:swing_leg].any() or lost[swing_leg + 1:].any())

    def reflex_leg(self, others, t: float) -> int | None:
        """A stance leg lowered to the seat's full depth without finding ground, if any."""
        p = self.p
        for j in others:
            if self.lost[j] and t - self._contact_t[j] >= p.reflex_give_up_s:
                return j
        return None

    def measured_com(self) -> np.ndarray:
        """The COM (world) from the estimate and the measured feet."""
        est = self.est
        return est.pos + est.R @ (self._com_k * self._feet_meas.sum(axis=0))

    def measured_margin(self, swing_leg: int) -> float:
        """The measured COM's margin inside the triangle of the feet other than swing_leg."""
        com = self.measured_com()
        tri = self.est.feet_world[[j for j in range(N_LEGS) if j != swing_leg], :2]
        return support_margin(com[:2], tri)
