"""The default task set evaluated in a few batched tensor operations (the controller's fast path).

:class:`FusedTasks` computes exactly what the task variables of
:func:`~torch_gpis.control.controller.default_tasks` compute (docs/model.md), but for all of
them at once: every Jacobian row that is a weighted combination ``c^T dp/dq + d^T dz/dq`` of a
tracked point goes through one :func:`~torch_gpis.control.robot.point_rows` call (one gather of
the points, one cross product, one matmul with the joint twists), the joint-space variables
(posture, joint limits) add to the diagonal of the normal equations, and every precision is one
matmul of a few per-robot factors with a constant selection matrix. Index maps are built once.

Row layout (``R = 61`` point rows, then ``Q`` posture and ``Q`` joint-limit rows): palm position
(3), table (one per table probe), object (one per object probe), tip potential (3), palm axis
(1), tip alignment (3), finger opposition (3, each the sum of the three tips' z-axis rows);
with grasp sites, the tip-site rows (9: tip ``t``'s position component ``k`` at ``3 t + k``)
follow the joint-limit rows, from a second :func:`~torch_gpis.control.robot.point_rows` call
(without sites they do not exist, so the system is exactly the one without the variable).
Hinge rows (table, object, joint limits) carry their hinge slope as a row scale ``s``: the row
is ``s J`` and enters the normal equations as ``rho s^2 J^T J``. Rows are linear in their
weights ``(c, d)``, so the contributions are scaled by ``sqrt(rho) s`` before the contraction
and ``A = Jw^T Jw`` needs no further weighting; large intermediates are updated in place
(fresh multi-megabyte buffers cost page faults at ``B = 1024``).
"""

from __future__ import annotations

import torch

from torch_gpis.control.robot import Kinematics, Robot, point_rows
from torch_gpis.control.tasks import soft_hinge
from torch_gpis.errors import InputDataError

#: Task names in the order of the diagnostics (the order of ``default_tasks``).
TASK_NAMES = (
    "palm_position",
    "palm_axis",
    "tip_potential",
    "tip_alignment",
    "opposition",
    "posture",
    "joint_limits",
    "table",
    "object",
    "tip_site",
)
#: The precision weights of :class:`~torch_gpis.control.controller.ControllerConfig` that may
#: be tensors (requiring grad) to differentiate the step with respect to them.
WEIGHTS = (
    "palm",
    "palm_axis",
    "tip",
    "align",
    "opposition",
    "posture",
    "arm_posture",
    "joint_limits",
    "table",
    "object",
)


class FusedTasks:
    """All default task variables as one linear least-squares system per robot.

    Args:
        robot: The robot.
        config: A :class:`~torch_gpis.control.controller.ControllerConfig`.
        field_points: Tracked points where the potential is evaluated (palm first, then tips).
        table_points: Names of the table probes; ``object_points`` of the object probes.
        posture: Posture target `(Q,)`; ``n_arm`` arm joints get the constant arm weight.
    """

    def __init__(
        self,
        robot: Robot,
        config,
        field_points: list[int],
        table_points: list[str],
        object_points: list[str],
        posture: torch.Tensor,
        n_arm: int,
    ) -> None:
        cfg = config
        self.robot, self.config = robot, cfg
        palm = robot.index("palm")[0]
        tips = [i for i, n in enumerate(robot.point_names) if n.endswith("_tip")]
        if field_points[: 1 + len(tips)] != [palm, *tips] or len(tips) != 3:
            raise InputDataError(
                "`robot` must track a palm and three fingertips (`*_tip`), and the field points "
                "must start with them"
            )
        field_index = {p: i for i, p in enumerate(field_points)}
        tab, obj = robot.index(*table_points), robot.index(*object_points)
        nq, nt, no = robot.n_joints, len(tab), len(obj)
        self.palm, self.tips, self.tab = palm, tips, tab
        self.n_rows = 3 + nt + no + 3 + 1 + 3 + 3
        self.n_q = nq
        # Contributions (point, c, d): palm position, table, then the variable ones (object,
        # tip potential with c = grad of the distance, palm axis, alignment), then opposition
        # (tip t, row i) last, so that its sums leave the rows a prefix of the contributions.
        self.points = [palm] * 3 + tab + obj + tips + [palm] + tips
        self.points += [t for t in tips for _ in range(3)]
        n_single = self.n_rows - 3  # contributions that are rows by themselves
        self.contrib_row = list(range(n_single)) + [n_single + i for _ in tips for i in range(3)]
        eye = torch.eye(3, dtype=torch.float64)
        head = torch.zeros(3 + nt, 2, 3, dtype=torch.float64)
        head[:3, 0] = eye
        head[3:, 0, 2] = 1.0
        tail = torch.zeros(9, 2, 3, dtype=torch.float64)
        tail[:, 1] = eye.repeat(3, 1)
        self._cd_head, self._cd_tail = head, tail
        self.dist_index = [field_index[k] for k in obj] + [1, 2, 3]  # object probes, tips
        self.n_zero = no + 3  # contributions with d = 0 among the variable ones
        # Hinges: table gaps z - (r + table + margin), object gaps dist - (r + margin).
        rad = robot.radius
        self._contact_off = torch.cat(
            [
                rad[tab] + cfg.table_height + cfg.table_margin,
                rad[obj] + cfg.object_margin,
            ]
        )
        lo, hi = robot.limits()
        self._limit_off = torch.cat([lo + cfg.joint_margin, -(hi - cfg.joint_margin)])
        self.posture = posture.to(torch.float64)
        # Precision = factors (1, f_palm clamped, 1 - f_tip clipped per tip) @ sel, where sel is
        # linear in the weights: sel = sum_w weight_w pattern_w. Weights given as tensors (to
        # differentiate through the step) rebuild sel on each call; floats build it once.
        rows = self.n_rows + 2 * nq
        pattern = torch.zeros(len(WEIGHTS), 5, rows, dtype=torch.float64)
        pat = dict(zip(WEIGHTS, pattern, strict=True))
        pat["palm"][1, 0:3] = 1.0
        pat["table"][0, 3 : 3 + nt] = 1.0
        pat["object"][0, 3 + nt : 3 + nt + no] = 1.0
        o = 3 + nt + no
        for t in range(3):
            pat["tip"][2 + t, o + t] = 1.0
            pat["align"][2 + t, o + 4 + t] = 1.0
        pat["palm_axis"][1, o + 3] = 1.0
        pat["opposition"][1, o + 7 : o + 10] = 1.0
        o += 10
        pat["arm_posture"][0, o : o + n_arm] = 1.0
        pat["posture"][1, o + n_arm : o + nq] = 1.0
        pat["joint_limits"][0, o + nq :] = 1.0
        self._pattern = pattern
        self._tensor_weights = any(isinstance(getattr(cfg, w), torch.Tensor) for w in WEIGHTS)
        sel = torch.zeros(5, rows, dtype=torch.float64)
        if not self._tensor_weights:
            for w, p in pat.items():
                sel[p != 0] = float(getattr(cfg, w))
        self._sel = sel
        # Value offsets of the tip-potential / palm-axis / alignment rows (targets 0, -1, -1).
        self._target_off = torch.tensor([0.0] * 3 + [1.0] * 4, dtype=torch.float64)
        # Row -> task indicator for the diagnostics.
        sizes = {
            "palm_position": (0, 3),
            "table": (3, 3 + nt),
            "object": (3 + nt, o - 10),
            "tip_potential": (o - 10, o - 7),
            "palm_axis": (o - 7, o - 6),
            "tip_alignment": (o - 6, o - 3),
            "opposition": (o - 3, o),
            "posture": (o, o + nq),
            "joint_limits": (o + nq, rows),
        }
        sizes["tip_site"] = (rows, rows + 9)
        group = torch.zeros(rows + 9, len(TASK_NAMES), dtype=torch.float64)
        for i, name in enumerate(TASK_NAMES):
            a, b = sizes[name]
            group[a:b, i] = 1.0
        self._group = group
        self._cache: dict[tuple[torch.dtype, torch.device], dict[str, torch.Tensor]] = {}

    def _consts(self, like: torch.Tensor) -> dict[str, torch.Tensor]:
        key = (like.dtype, like.device)
        if key not in self._cache:
            tree = self.robot.tree(like)
            dev = like.device
            self._cache[key] = {
                "points": torch.tensor(self.points, device=dev),
                "contrib_row": torch.tensor(self.contrib_row, device=dev),
                "mask": tree.mask[self.points],
                "coupling": tree.coupling,
                "cd_head": self._cd_head.to(like).permute(1, 2, 0).contiguous(),
                "cd_tail": self._cd_tail.to(like).permute(1, 2, 0).contiguous(),
                "tab": torch.tensor(self.tab, device=dev),
                "palm_tips": torch.tensor([self.palm, *self.tips], device=dev),
                "site_mask": tree.mask[[t for t in self.tips for _ in range(3)]],
                "site_points": torch.tensor([t for t in self.tips for _ in range(3)], device=dev),
                "site_c": torch.eye(3, dtype=like.dtype, device=dev).repeat(3, 1).mT.contiguous(),
                "dist_index": torch.tensor(self.dist_index, device=dev),
                "contact_off": self._contact_off.to(like),
                "limit_off": self._limit_off.to(like),
                "posture": self.posture.to(like),
                "sel": self._sel.to(like),
                "pattern": self._pattern.to(like),
                "target_off": self._target_off.to(like),
                "group": self._group.to(like),
                "ones": torch.ones(self.n_rows + 2 * self.n_q, dtype=like.dtype, device=dev),
            }
        return self._cache[key]

    def normal_equations(
        self,
        q: torch.Tensor,
        kin: Kinematics,
        fgh: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
        approach: torch.Tensor | None,
        sites: torch.Tensor | None = None,
        site_scale: torch.Tensor | None = None,
        tip_scale: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Normal equations of all task variables and their residuals.

        Args:
            q: Joints `(B, Q)`.
            kin: :meth:`Robot.kinematics` at ``q``.
            fgh: The potential's value `(B, M)`, gradient `(B, M, 3)` and Hessian
                `(B, M, 3, 3)` at the field points.
            approach: Approach points `(B, 3)` or None.
            sites: Optional fingertip sites `(B, 3, 3)` (:class:`~torch_gpis.control.tasks.
                TipSite`).
            site_scale: Their per-robot scales `(B,)` (with ``sites``).
            tip_scale: Optional per-tip factors `(B, 3)` of the tip-potential and alignment
                precisions (they multiply the tips' factors ``1 - f(tip)``, which only those
                rows use); None leaves the system exactly as without.

        Returns:
            ``A`` `(B, Q, Q)` (``sum rho J^T J``), ``b`` `(B, Q)` (``sum J^T rho (y* - y)``),
            the residuals ``y - y*`` `(B, R + 2Q)` (`(B, R + 2Q + 9)` with sites), the
            precisions ``rho`` likewise and the tip distances ``f / sigma`` `(B, 3)`.
        """
        cfg, k = self.config, self._consts(q)
        f, g, h = fgh
        n_b = q.shape[0]
        # Field: soft-normalised gradient n = g / sigma, distance f / sigma and its gradient.
        sigma = torch.sqrt((g * g).sum(-1) + cfg.grad_floor**2)  # (B, M)
        n = g / sigma[..., None]
        dist = f / sigma
        hg = (h @ g.unsqueeze(-1)).squeeze(-1)  # H g (B, M, 3)
        ddist = n - (dist / sigma.square())[..., None] * hg
        # Palm and tips: dn^T z = H^T z / sigma - H g (g . z) / sigma^3 (dn/dx of n = g/sigma).
        fr = kin.frames  # (B, 2, 3, K)
        z4 = kin.z[:, k["palm_tips"]]  # (B, 4, 3)
        s4 = sigma[:, :4, None]
        gz = (g[:, :4] * z4).sum(-1, keepdim=True)
        dnz = (h[:, :4].mT @ z4.unsqueeze(-1)).squeeze(-1) / s4 - hg[:, :4] * (gz / s4**3)
        v, dvz = n[:, 0], dnz[:, 0]
        zp = z4[:, 0]
        f_p = f[:, 0]
        if approach is not None:
            lo, hi = cfg.far_field
            dp = kin.pos[:, self.palm] - approach
            rho_a = dp.norm(dim=-1, keepdim=True).clamp_min(1e-9)
            r = dp / rho_a
            t = ((f[:, :1] - lo) / (hi - lo)).clamp(0.0, 1.0)
            lam = t * t * (3.0 - 2.0 * t)
            dlam = (6.0 * t * (1.0 - t) / (hi - lo)) * g[:, 0]  # (B, 3)
            rz = (r * zp).sum(-1, keepdim=True)
            # dv^T z for dv = (1 - lam) dn + lam (I - r r^T) / rho + (r - n) dlam^T
            dvz = (1.0 - lam) * dvz + lam * (zp - r * rz) / rho_a
            dvz = dvz + ((r - v) * zp).sum(-1, keepdim=True) * dlam
            v = (1.0 - lam) * v + lam * r
        # Residuals y - y*, precisions and hinge slopes s of all rows.
        gaps = torch.cat([fr[:, 0, 2, k["tab"]], dist[:, k["dist_index"][:-3]]], 1)
        y_c, dy_c = soft_hinge(gaps - k["contact_off"], cfg.contact_width)
        y_l, dy_l = soft_hinge(torch.cat([q, -q], 1) - k["limit_off"], cfg.joint_width)
        nq, n_r = self.n_q, self.n_rows
        y_lim = y_l[:, :nq] - y_l[:, nq:]
        opp = z4[:, 1:].sum(1)
        y_afs = torch.cat(
            [dist[:, 1:4], (zp * v).sum(-1, keepdim=True), (n[:, 1:4] * z4[:, 1:]).sum(-1)], 1
        )
        res = torch.cat(
            [cfg.palm_step * v, y_c, y_afs + k["target_off"], opp, q - k["posture"], y_lim], 1
        )
        fac_tip = (1.0 - f[:, 1:4]).clamp_min(0.0)
        if tip_scale is not None:
            fac_tip = fac_tip * tip_scale  # the tip potential and alignment rows of each tip
        fac = torch.cat([f.new_ones(n_b, 1), f_p.clamp(0.0, 1.0)[:, None], fac_tip], 1)
        rho = fac @ self._selection(k)  # (B, R + 2Q)
        ones = k["ones"]
        s = torch.cat(
            [
                ones[:3].expand(n_b, -1),
                dy_c,
                ones[: n_r - 3 - dy_c.shape[1] + nq].expand(n_b, -1),
                dy_l[:, :nq] + dy_l[:, nq:],
            ],
            1,
        )
        # Rows are linear in (c, d): weighting the contributions by sqrt(rho) s gives the
        # weighted rows directly, so that A = Jw^T Jw and b = -Jw^T (sqrt(rho) res).
        sqrho = rho.sqrt()
        if sqrho.requires_grad:
            # sqrt's derivative is infinite at rho = 0 (a tip or palm factor clamped to zero),
            # where the clamp's own derivative is 0: give the product its limit 0, not NaN.
            pos = rho > 0
            sqrho = torch.where(pos, rho, 1.0).sqrt() * pos
        sw = sqrho * s
        zeros = q.new_zeros(n_b, self.n_zero, 3)
        c_var = torch.cat([ddist[:, k["dist_index"]], dvz[:, None], dnz[:, 1:]], 1)
        d_var = torch.cat([zeros, v[:, None], n[:, 1:4]], 1)
        cd_var = torch.stack([c_var.mT, d_var.mT], 1)  # (B, 2, 3, 24) component-major
        cd = torch.cat(
            [k["cd_head"].expand(n_b, -1, -1, -1), cd_var, k["cd_tail"].expand(n_b, -1, -1, -1)],
            -1,
        )
        cd.mul_(sw[:, k["contrib_row"]][:, None, None])
        jc = point_rows(kin, k["mask"], fr[..., k["points"]], cd)  # (B, N, J)
        jc[:, -9:-6].add_(jc[:, -6:-3]).add_(jc[:, -3:])  # opposition: sum over the tips
        jr = jc[:, :-6]  # (B, R, J), weighted rows in URDF joints
        # Normal equations in URDF joints, then through the coupling: C^T (Jr^T Jr) C.
        cpl = k["coupling"]
        a = cpl.mT @ (jr.mT @ jr) @ cpl
        b = -(cpl.mT @ (jr.mT @ (sqrho[:, :n_r] * res[:, :n_r]).unsqueeze(-1))).squeeze(-1)
        # Joint-space rows (posture, limits): diagonal, row scale s.
        rs = rho[:, n_r:] * s[:, n_r:]
        a.diagonal(dim1=-2, dim2=-1).add_((rs * s[:, n_r:]).unflatten(1, (2, nq)).sum(1))
        b = b - (rs * res[:, n_r:]).unflatten(1, (2, nq)).sum(1)
        if sites is not None:
            # Tip sites: rows sqrt(rho) e_k^T dp_tip/dq, rho = w s (1 - f(tip)) per tip.
            rho_s = cfg.site * site_scale[:, None] * (1.0 - f[:, 1:4]).clamp_min(0.0)
            rho_s = rho_s.repeat_interleave(3, dim=1)  # (B, 9)
            sq_s = rho_s.sqrt()
            if sq_s.requires_grad:
                pos = rho_s > 0
                sq_s = torch.where(pos, rho_s, 1.0).sqrt() * pos
            res_s = (kin.pos[:, self.tips] - sites).flatten(1)
            c_s = k["site_c"].expand(n_b, -1, -1)
            cd_s = torch.stack([c_s, torch.zeros_like(c_s)], 1) * sq_s[:, None, None]
            js = point_rows(kin, k["site_mask"], fr[..., k["site_points"]], cd_s)  # (B, 9, J)
            a = a + cpl.mT @ (js.mT @ js) @ cpl
            b = b - (cpl.mT @ (js.mT @ (sq_s * res_s).unsqueeze(-1))).squeeze(-1)
            res, rho = torch.cat([res, res_s], 1), torch.cat([rho, rho_s], 1)
        return a, b, res, rho, dist[:, 1:4]

    def _selection(self, k: dict[str, torch.Tensor]) -> torch.Tensor:
        """The weight selection matrix `(5, R + 2Q)` (rebuilt when weights are tensors)."""
        if not self._tensor_weights:
            return k["sel"]
        like = k["sel"]
        w = torch.stack(
            [torch.as_tensor(getattr(self.config, n), dtype=like.dtype, device=like.device)
             for n in WEIGHTS]
        )  # fmt: skip
        return (w[:, None, None] * k["pattern"]).sum(0)

    def diagnostics(
        self, res: torch.Tensor, rho: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Per task ``|y* - y|`` and ``sum rho (y* - y)^2``, each `(B,)` (tip_site 0 without)."""
        sq = res * res
        group = self._consts(res)["group"][: res.shape[1]]
        both = torch.stack([sq, rho * sq]) @ group  # (2, B, T)
        errors = dict(zip(TASK_NAMES, both[0].sqrt().unbind(1), strict=True))
        costs = dict(zip(TASK_NAMES, both[1].unbind(1), strict=True))
        return errors, costs
