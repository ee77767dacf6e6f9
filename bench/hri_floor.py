"""The HRI reward rules written by hand in vectorised numpy: the floor the engine is measured
against (bench/engine.py), and an independent check of its results.

It implements exactly what `hri_disassembly.toml` says with none of the engine's generality:
no parser, no events, no per-condition bookkeeping. The geometry of the Approach conditions
(plane and circle fit, memberships) is the same numpy code the engine uses,
`cep_supervisor.engine.trajectory`: the floor measures the cost of everything around it.
"""

from __future__ import annotations

import numpy as np

from cep_supervisor.engine import trajectory as paths

NAN = np.nan
DT = 0.01


def _transition(active, start_t, gen_t, gen_f, end_t, end_f, gate=None):
    """The interval rule (docs/language.md): start where start & general & not end, end where
    general fails or end holds; a gated element ends where its gate is off."""
    can_start = ~active & start_t & gen_t & end_f
    stops = gen_f | end_t
    if gate is not None:
        can_start &= gate
        stops = stops | ~gate
    stop = active & stops
    return (active | can_start) & ~stop, can_start, stop


class HriFloor:
    def __init__(self, n: int):
        self.n = n
        z = np.zeros(n, dtype=bool)
        self.episode = np.full(n, -1)
        self.ep_tick = np.zeros(n, dtype=np.int64)
        self.first_y = np.full(n, NAN)
        self.hist = np.full((n, 10, 2), NAN)
        self.sit = {k: z.copy() for k in ("HB", "CL", "CR", "LL", "LR", "DL", "DR")}
        self.wait, self.extract, self.place = z.copy(), z.copy(), z.copy()
        self.e_start, self.e_end = np.full(n, NAN), np.full(n, NAN)
        self.p_start, self.p_end = np.full(n, NAN), np.full(n, NAN)
        self.both = {k: z.copy() for k in ("HB", "CL", "CR", "LL", "LR", "DL", "DR")}
        self.correct_done = {"CL": z.copy(), "CR": z.copy()}
        self.counts = np.zeros((n, 8), dtype=np.int64)
        self.rows = np.arange(n)
        self.path = paths.empty_stats(n)
        self.approach = {
            "DL": ((("<", -50.0), ("<", 0.1), ("<", 0.2)), self._fuzzy(9)),
            "DR": (((">", 50.0), ("<", 0.1), ("<", 0.2)), self._fuzzy(7)),
        }

    @staticmethod
    def _fuzzy(cls: int):
        return tuple(
            ((">=", 50.0), ("<=", 100.0)) if k == cls else ((">=", 0.0),) for k in range(26)
        )

    def _reset(self, fresh):
        self.ep_tick[fresh] = 0
        self.first_y[fresh] = NAN
        for group in (self.sit, self.both, self.correct_done):
            for arr in group.values():
                arr[fresh] = False
        for arr in (self.wait, self.extract, self.place):
            arr[fresh] = False
        for arr in (self.e_start, self.e_end, self.p_start, self.p_end):
            arr[fresh] = NAN
        self.counts[fresh] = 0
        self.path = {
            k: np.where(fresh.reshape((-1,) + (1,) * (v.ndim - 1)), 0.0, v)
            for k, v in self.path.items()
        }

    def step(self, f: dict, step: np.ndarray, episode: np.ndarray):
        fresh = episode != self.episode
        if fresh.any():
            self._reset(fresh)
        self.episode = episode
        tcp, prev, kp, target, mode = (
            f["tcp"],
            f["tcp_prev"],
            f["keypoints"],
            f["target"],
            f["hri_mode"],
        )
        x, y = tcp[:, 0], tcp[:, 1]
        # level I: the properties the rules use
        first = self.ep_tick == 0
        self.first_y = np.where(first, y, self.first_y)
        disp = y - self.first_y
        pos = self.ep_tick % 10
        old = self.hist[self.rows, pos]
        old[self.ep_tick < 10] = NAN
        self.hist[self.rows, pos] = tcp[:, :2]
        trend_x, trend_y = x - old[:, 0], y - old[:, 1]
        diff = tcp[:, :2] - prev[:, :2]
        vel = np.sqrt((diff * diff).sum(1) + (tcp[:, 2] - prev[:, 2]) ** 2) / DT
        dt2 = target - tcp[:, :2]
        ted = np.sqrt((dt2 * dt2).sum(1))
        d = kp - tcp[:, None, :]
        d2 = np.einsum("nkd,nkd->nk", d, d)
        d2[np.isnan(d2)] = np.inf
        idx = d2.argmin(1)
        best = d2[self.rows, idx]
        seen = np.isfinite(best)
        near = kp[self.rows, idx]
        hx = np.where(seen, near[:, 0], NAN)
        hy = np.where(seen, near[:, 1], NAN)
        hmin = np.where(seen, np.sqrt(best), NAN)
        # level II: situations, then steps gated by them
        m0_t, m0_f = mode == 0.0, (mode < 0.0) | (mode > 0.0)
        m1_t, m1_f = mode == 1.0, (mode < 1.0) | (mode > 1.0)
        T = np.ones(self.n, dtype=bool)
        s = self.sit
        s["HB"], *_ = _transition(s["HB"], T, hx < 0, hx >= 0, ~T, T)
        for key, m_t, m_f, left in (
            ("CL", m0_t, m0_f, True),
            ("CR", m0_t, m0_f, False),
            ("LL", m1_t, m1_f, True),
            ("LR", m1_t, m1_f, False),
        ):
            side_t, side_f = (hy > 0, hy <= 0) if left else (hy < 0, hy >= 0)
            if key == "CL":
                end_t, end_f = (disp <= -0.11) | (disp > 0.11), (disp > -0.11) & (disp <= 0.11)
            elif key == "CR":
                end_t, end_f = (disp <= -0.11) | (disp >= 0.11), (disp > -0.11) & (disp < 0.11)
            else:
                end_t, end_f = ~T, T
            s[key], *_ = _transition(s[key], hx > 0, m_t & side_t, m_f | side_f, end_t, end_f)
        for key, start, side_t, side_f in (
            ("DL", y <= -0.1, hy > 0, hy <= 0),
            ("DR", y >= 0.1, hy < 0, hy >= 0),
        ):
            s[key], *_ = _transition(s[key], start, m0_t & side_t, m0_f | side_f, ~T, T)
        self.wait, *_ = _transition(self.wait, T, hx < 0, hx >= 0, ~T, T, gate=s["HB"])
        gate_e = s["CL"] | s["CR"] | s["LL"] | s["LR"]
        ext_t, ext_f = (disp >= -0.11) & (disp < 0.11), (disp < -0.11) | (disp >= 0.11)
        self.extract, e_on, e_off = _transition(self.extract, T, ext_t, ext_f, ~T, T, gate_e)
        plc_start = (disp <= -0.1) | (disp >= 0.1)
        was_placing = self.place
        self.place, p_on, p_off = _transition(
            self.place, plc_start, ted > 0.01, ted <= 0.01, ~T, T, s["DL"] | s["DR"]
        )
        if self.place.any():
            self.path = paths.add_points(self.path, tcp, self.place, self.place & ~was_placing)
        self.e_start = np.where(e_on, step, self.e_start)
        self.e_end = np.where(e_off, step, self.e_end)
        self.p_start = np.where(p_on, step, self.p_start)
        self.p_end = np.where(p_off, step, self.p_end)
        e_s, e_e = self.e_start, np.where(self.extract, step + 1.0, self.e_end)
        p_s, p_e = self.p_start, np.where(self.place, step + 1.0, self.p_end)
        overlaps = (e_s < p_s) & (p_s < e_e) & (e_e < p_e)
        dur_e, dur_p = e_e - e_s, p_e - p_s
        # level III: each solution's conditions, consolidated by rank (|v|, negative first)
        value_rank = {1: 1, -2: 2, 20: 3, -50: 4}
        values = np.array([0.0, 1.0, -2.0, 20.0, -50.0])
        acc = np.zeros(self.n, dtype=np.int64)
        success = np.zeros(self.n, dtype=bool)
        failure = np.zeros(self.n, dtype=bool)
        hint = np.zeros((self.n, 2), dtype=np.int8)
        steps_of = {
            "HB": self.wait,
            "CL": self.extract,
            "CR": self.extract,
            "LL": self.extract,
            "LR": self.extract,
            "DL": self.place,
            "DR": self.place,
        }
        hinted = []

        def fire(mask, value, term=None):
            nonlocal acc, success, failure
            acc = np.maximum(acc, mask * value_rank[value])
            if term == "success":
                success |= mask
            elif term == "failure":
                failure |= mask

        for key in ("HB", "CL", "CR", "LL", "LR", "DL", "DR"):
            both = s[key] & steps_of[key]
            prev_both = self.both[key]
            self.both[key] = both
            ev = both | prev_both
            if key == "HB":
                fire(ev & (vel == 0.0), 1)
                fire(ev & ((vel < 0.0) | (vel > 0.0)), -2)
                continue
            if key in ("DL", "DR"):
                if ev.any():
                    ok, bad = paths.evaluate(paths.features(self.path, 0.005), *self.approach[key])
                    fire(ev & ok, 1)
                    fire(ev & bad, -2)
                fire(ev & (dur_p >= 500), -50, "failure")
                fire(ev & (ted <= 0.02), 20, "success")
                trend = trend_y >= 0 if key == "DL" else trend_y <= 0
                hinted.append((both, trend_x >= 0, 0, -1))
                hinted.append((both, trend, 1, -1 if key == "DL" else 1))
                continue
            away = -1.0 if key in ("CL", "LR") else 1.0  # the direction the TCP must move in y
            dir_t = y < prev[:, 1] if away < 0 else y > prev[:, 1]
            dir_f = y >= prev[:, 1] if away < 0 else y <= prev[:, 1]
            fire(ev & dir_t, 1)
            fire(ev & dir_f, -2)
            fire(ev & (dur_e >= 500), -50, "failure")
            if key in ("CL", "CR"):
                fire(ev & (hmin <= 0.15), -50, "failure")
            wrong = disp >= 0.1 if away < 0 else disp <= -0.1
            fire(ev & wrong, -50, "failure")
            correct = disp <= -0.1 if away < 0 else disp >= 0.1
            if key in ("CL", "CR"):
                opened = both & ~prev_both
                done = self.correct_done[key] & ~opened
                got = ev & correct & overlaps & ~done
                self.correct_done[key] = done | got
                fire(got, 20)
            else:
                fire(ev & correct, 20, "success")
            hinted.append((both, trend_y >= 0 if away < 0 else trend_y <= 0, 1, int(away)))
        for k, (both, when, _, _) in enumerate(hinted):
            self.counts[:, k] = (self.counts[:, k] + 1) * (both & when)
        for k in reversed(range(len(hinted))):  # model order; the first listed wins
            both, when, comp, h = hinted[k]
            mask = self.counts[:, k] >= 10
            hint[mask, comp] = h
        self.ep_tick += 1
        terminate = np.where(failure, 2, np.where(success, 1, 0)).astype(np.int8)
        return values[acc], acc > 0, terminate, hint
