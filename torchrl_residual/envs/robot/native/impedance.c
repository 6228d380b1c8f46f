/* Native 1 kHz loop of the paper's Cartesian impedance controller (Sec. III-A) on MuJoCo.
 *
 * The same law, in the same order of operations, as
 * torchrl_residual.envs.robot.controller.CartesianImpedanceController (the Python per-tick path):
 *
 *   filter:  p_d <- (1 - a) p_d + a p_t,  q_d <- q_d exp(a log(q_d^-1 q_t))     (mju_subQuat/quatIntegrate)
 *   errors:  e = [p_d - p; R (q_d (-) q)],  e_ns = q_ns - q                       (world frame)
 *   [F; t] = [K; k_ns] [e; e_ns] - [D; d_ns] [J dq; dq]
 *   x      = (J J^T + reg I)^-1 J t                                               (mju_cholFactor/cholSolve)
 *   F     <- F - x - (c + B vec(R))                                               (unmodelled block weight)
 *   tau    = J^T F + t + qfrc_bias, torque-rate limit, torque clip
 *
 * The TCP pose and the geometric Jacobian J come from MuJoCo (site_xpos/site_xmat and mj_jacSite, the
 * reference backend) or from a serial kinematic chain exported once from pytorch-kinematics (chain != 0):
 *
 *   T = T_wb prod_f S_f Rot(a_f, q_j(f)),   J[:, j] = [z_j x (p - o_j); z_j]
 *
 * with S_f the frame's fixed transform (link offset times joint offset), a_f its joint axis, o_j and z_j the
 * joint's origin and axis in the world (tr_chain_kinematics).
 *
 * and per tick: ctrl <- tau, mj_step2 + mj_step1 (dm_control's legacy_step; mj_step + mj_step1 for RK4), a
 * stop at the first tick that raises a new MuJoCo warning (what dm_control's check_invalid_state reports as a
 * PhysicsError), and zero torques from the first non-finite torque on (the task's blow-up handling).
 *
 * Compiled at first use by torchrl_residual.envs.robot.native against the mujoco wheel's headers and library.
 */

#include <math.h>
#include <string.h>

#include <mujoco/mujoco.h>

/* Keep in sync with torchrl_residual.envs.robot.native._Controller (ctypes.Structure, same field order). */
typedef struct {
  int n;               /* arm joints (= actuators) */
  int site;            /* TCP site id */
  int qadr, dadr;      /* first arm joint's qpos / dof address (consecutive) */
  int has_block;       /* subtract the unmodelled block wrench */
  int rk4;             /* model integrator is RK4 */
  const int* actuators;  /* [n] actuator ids, joint order */
  double alpha;        /* set-point filter weight per tick */
  double reg;          /* regularisation of J J^T */
  double rate_step;    /* torque-rate limit per tick (N m), may be inf */
  const double* G1;    /* [6 + n] [K; k_ns] */
  const double* G2;    /* [6 + n] [D; d_ns] */
  const double* limits;  /* [n] torque limits */
  const double* block_B; /* [6 x 9] row-major */
  const double* block_c; /* [6] */
  double* p_des;       /* [3] filtered set-point position (state) */
  double* q_des;       /* [4] filtered set-point orientation (state) */
  const double* a_p_tgt; /* [3] alpha * target position */
  const double* q_tgt; /* [4] target orientation */
  const double* q_ns;  /* [n] null-space posture */
  double* tau_prev;    /* [n] last command (state; the law's output lands here) */
  double* jac;         /* [6 x nv] scratch for mj_jacSite */
  int chain;           /* 1: pose and Jacobian from the exported chain below, 0: from MuJoCo */
  int n_frames;        /* frames of the chain, root to TCP */
  const double* chain_static;  /* [n_frames x 16] row-major 4x4: parent frame -> frame, before its joint */
  const double* chain_axis;    /* [n_frames x 3] joint axis in the frame */
  const int* chain_revolute;   /* [n_frames] 1 if the frame's joint is revolute (0: fixed) */
  const double* chain_base;    /* [16] row-major 4x4: the chain's root in the world */
} tr_controller;

#define TR_MAXN 16

int tr_header_version(void) { return mjVERSION_HEADER; }

int tr_max_joints(void) { return TR_MAXN; }

static inline double clip(double v, double lo, double hi) {
  /* NaN passes through, as NumPy's clip ufunc */
  return v < lo ? lo : (v > hi ? hi : v);
}

/* out = a b for rigid transforms stored as the top 3 rows of a row-major 4x4 (out must not alias a or b). */
static void mul34(double* out, const double* a, const double* b) {
  for (int i = 0; i < 3; i++) {
    const double* r = a + 4 * i;
    for (int k = 0; k < 4; k++) out[4 * i + k] = r[0] * b[k] + r[1] * b[4 + k] + r[2] * b[8 + k];
    out[4 * i + 3] += r[3];
  }
}

/* out = a Rot(axis, th): a's rotation times the rotation by th about the unit axis (Rodrigues). */
static void mul_rot(double* out, const double* a, const double* axis, double th) {
  const double ct = cos(th), st = sin(th), vt = 1.0 - ct;
  const double x = axis[0], y = axis[1], z = axis[2];
  const double r[9] = {ct + x * x * vt,     x * y * vt - z * st, x * z * vt + y * st,
                       y * x * vt + z * st, ct + y * y * vt,     y * z * vt - x * st,
                       z * x * vt - y * st, z * y * vt + x * st, ct + z * z * vt};
  for (int i = 0; i < 3; i++) {
    const double* row = a + 4 * i;
    for (int k = 0; k < 3; k++) out[4 * i + k] = row[0] * r[k] + row[1] * r[3 + k] + row[2] * r[6 + k];
    out[4 * i + 3] = row[3];
  }
}

/* TCP position [3], orientation matrix [9] (row-major) and Jacobian [6 x n] (row-major) in the world from
 * the exported chain at the joint positions q [n]. Returns 0, or -1 if the chain's joints are not n. */
int tr_chain_kinematics(const tr_controller* c, const double* q, double* xpos, double* xmat, double* J) {
  const int n = c->n;
  double T[12], S[12], o[3 * TR_MAXN], z[3 * TR_MAXN];
  int j = 0;
  memcpy(T, c->chain_base, sizeof T);
  for (int f = 0; f < c->n_frames; f++) {
    mul34(S, T, c->chain_static + 16 * f);
    if (c->chain_revolute[f]) {
      if (j >= n) return -1;
      const double* a = c->chain_axis + 3 * f;
      for (int i = 0; i < 3; i++) {
        o[3 * j + i] = S[i * 4 + 3];
        z[3 * j + i] = S[i * 4 + 0] * a[0] + S[i * 4 + 1] * a[1] + S[i * 4 + 2] * a[2];
      }
      mul_rot(T, S, a, q[j]);
      j++;
    } else {
      memcpy(T, S, sizeof T);
    }
  }
  if (j != n) return -1;
  for (int i = 0; i < 3; i++) {
    xpos[i] = T[i * 4 + 3];
    for (int k = 0; k < 3; k++) xmat[i * 3 + k] = T[i * 4 + k];
  }
  for (j = 0; j < n; j++) {
    const double* zj = z + 3 * j;
    const double r[3] = {xpos[0] - o[3 * j], xpos[1] - o[3 * j + 1], xpos[2] - o[3 * j + 2]};
    J[0 * n + j] = zj[1] * r[2] - zj[2] * r[1];
    J[1 * n + j] = zj[2] * r[0] - zj[0] * r[2];
    J[2 * n + j] = zj[0] * r[1] - zj[1] * r[0];
    for (int i = 0; i < 3; i++) J[(3 + i) * n + j] = zj[i];
  }
  return 0;
}

/* The law on the current state and filtered set-point; result in c->tau_prev. */
int tr_law(const mjModel* m, const mjData* d, tr_controller* c, int rate_limit) {
  const int n = c->n, nv = m->nv;
  const double* qpos = d->qpos + c->qadr;
  const double* qvel = d->qvel + c->dadr;
  const double* xpos = d->site_xpos + 3 * c->site;
  const double* xmat = d->site_xmat + 9 * c->site;
  double J[6 * TR_MAXN], u[6 + TR_MAXN], v[6 + TR_MAXN], ft[6 + TR_MAXN], tau[TR_MAXN];
  double JJt[36], v6[6], x6[6], qcur[4], rloc[3], cpos[3], cmat[9];
  if (n < 1 || n > TR_MAXN) return -1;

  if (c->chain) {
    /* pose and Jacobian [6, n] from the exported chain */
    if (tr_chain_kinematics(c, qpos, cpos, cmat, J)) return -1;
    xpos = cpos;
    xmat = cmat;
  } else {
    /* Jacobian [6, n]: the arm's columns of mj_jacSite's [6, nv] */
    mj_jacSite(m, d, c->jac, c->jac + 3 * nv, c->site);
    for (int i = 0; i < 6; i++)
      for (int j = 0; j < n; j++) J[i * n + j] = c->jac[i * nv + c->dadr + j];
  }

  /* u = [p_des - p; R (q_des (-) q); q_ns - q] */
  for (int i = 0; i < 3; i++) u[i] = c->p_des[i] - xpos[i];
  mju_mat2Quat(qcur, xmat);
  mju_subQuat(rloc, c->q_des, qcur);
  mju_mulMatVec3(u + 3, xmat, rloc);
  for (int j = 0; j < n; j++) u[6 + j] = c->q_ns[j] - qpos[j];

  /* v = [J dq; dq];  [F; t] = G1 u - G2 v */
  for (int i = 0; i < 6; i++) {
    double s = 0.0;
    for (int j = 0; j < n; j++) s += J[i * n + j] * qvel[j];
    v[i] = s;
  }
  for (int j = 0; j < n; j++) v[6 + j] = qvel[j];
  for (int i = 0; i < 6 + n; i++) ft[i] = c->G1[i] * u[i] - c->G2[i] * v[i];
  double* F = ft;
  const double* t = ft + 6;

  /* null space: F <- F - (J J^T + reg I)^-1 J t */
  for (int i = 0; i < 6; i++) {
    for (int k = 0; k < 6; k++) {
      double s = 0.0;
      for (int j = 0; j < n; j++) s += J[i * n + j] * J[k * n + j];
      JJt[i * 6 + k] = s;
    }
    JJt[i * 6 + i] += c->reg;
  }
  mju_cholFactor(JJt, 6, 0.0);
  for (int i = 0; i < 6; i++) {
    double s = 0.0;
    for (int j = 0; j < n; j++) s += J[i * n + j] * t[j];
    v6[i] = s;
  }
  mju_cholSolve(x6, JJt, v6, 6);
  for (int i = 0; i < 6; i++) F[i] -= x6[i];

  /* the block's weight the controller's model does not know: F <- F - B vec(R) - c */
  if (c->has_block) {
    for (int i = 0; i < 6; i++) {
      double s = 0.0;
      for (int k = 0; k < 9; k++) s += c->block_B[i * 9 + k] * xmat[k];
      F[i] = (F[i] - s) - c->block_c[i];
    }
  }

  /* tau = J^T F + t + qfrc_bias, then the limits */
  const double* bias = d->qfrc_bias + c->dadr;
  for (int j = 0; j < n; j++) {
    double s = 0.0;
    for (int i = 0; i < 6; i++) s += J[i * n + j] * F[i];
    tau[j] = (s + t[j]) + bias[j];
  }
  for (int j = 0; j < n; j++) {
    double x = tau[j];
    if (rate_limit) x = clip(x - c->tau_prev[j], -c->rate_step, c->rate_step) + c->tau_prev[j];
    c->tau_prev[j] = clip(x, -c->limits[j], c->limits[j]);
  }
  return 0;
}

/* One controller tick without stepping: filter, then the law (CartesianImpedanceController.compute). */
int tr_compute(const mjModel* m, const mjData* d, tr_controller* c) {
  double rloc[3];
  const double keep = 1.0 - c->alpha;
  for (int i = 0; i < 3; i++) c->p_des[i] = c->p_des[i] * keep + c->a_p_tgt[i];
  mju_subQuat(rloc, c->q_tgt, c->q_des);
  mju_quatIntegrate(c->q_des, rloc, c->alpha);
  return tr_law(m, d, c, 1);
}

/* n_ticks of (tick, ctrl, physics step).
 *
 * zero_ctrl: start with zero torques (a blow-up was already detected; the law is not evaluated).
 * out[0]: ticks done; out[1]: 1 if torques were zeroed (non-finite law output, or zero_ctrl);
 * out[2]: bitmask of the MuJoCo warnings newly raised at the last tick (the loop stops there), 0 if none.
 * Returns 0, or -1 on a bad argument.
 */
int tr_control_loop(const mjModel* m, mjData* d, tr_controller* c, int n_ticks, int zero_ctrl, int* out) {
  const int n = c->n;
  int before[mjNWARNING];
  out[0] = 0;
  out[1] = zero_ctrl ? 1 : 0;
  out[2] = 0;
  if (n < 1 || n > TR_MAXN || n_ticks < 0) return -1;
  for (int k = 0; k < n_ticks; k++) {
    if (!out[1]) {
      if (tr_compute(m, d, c)) return -1;
      int finite = 1;
      for (int j = 0; j < n; j++) finite &= isfinite(c->tau_prev[j]) ? 1 : 0;
      if (finite) {
        for (int j = 0; j < n; j++) d->ctrl[c->actuators[j]] = c->tau_prev[j];
      } else {
        out[1] = 1;
      }
    }
    if (out[1])
      for (int j = 0; j < n; j++) d->ctrl[c->actuators[j]] = 0.0;
    for (int w = 0; w < mjNWARNING; w++) before[w] = d->warning[w].number;
    if (c->rk4) {
      mj_step(m, d);
    } else {
      mj_step2(m, d);
    }
    mj_step1(m, d);
    out[0] = k + 1;
    int mask = 0;
    for (int w = 0; w < mjNWARNING; w++)
      if (d->warning[w].number > before[w]) mask |= 1 << w;
    if (mask) {
      out[2] = mask;
      return 0;
    }
  }
  return 0;
}
