// Fused CPU kernels of the PCG stream: eq. (1)'s rigid warp grid (at the end of this file) and
// eq. (2)'s per-pair error: alpha * mean_c clamp((1 - SSIM) / 2, 0, 1)
// + (1 - alpha) * mean_c |x - y|, with Monodepth2's SSIM (3x3 mean over a reflection-padded
// image, C1 = 0.01^2, C2 = 0.03^2), and its gradient with respect to x (issue #17).
//
// An accelerator of the one torch formulation of eq. (2), dcpi.losses.photometric.photometric_error
// (the reference, differentiated by autograd): the same maths, Monodepth2's exact SSIM, tested against
// it at stated tolerances on values and gradients (tests/test_fused_kernel.py). What changes is the
// memory traffic: the torch formulation makes some thirty passes over (B,3,H,W) tensors in the forward
// and sixty in the backward; here the forward is one pass and the backward three (the forward's
// quantities are recomputed rather than stored). Build with -ffp-contract=off (no fused
// multiply-add, which would round differently); loops are written so that the compiler
// vectorises them over the image columns.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

// The nine-term 3x3 sum of dcpi.losses.photometric.box3 at column j of three rows:
// ((((((((r0[j] + r0[j+1]) + r0[j+2]) + r1[j]) + r1[j+1]) + r1[j+2]) + r2[j]) + r2[j+1]) + r2[j+2]).
#define SUM9(r0, r1, r2, j)                                                                     \
  ((((((((r0[j] + r0[j + 1]) + r0[j + 2]) + r1[j]) + r1[j + 1]) + r1[j + 2]) + r2[j]) + r2[j + 1]) + \
   r2[j + 2])
#define SUM9P(a0, b0, a1, b1, a2, b2, j)                                                          \
  ((((((((a0[j] * b0[j] + a0[j + 1] * b0[j + 1]) + a0[j + 2] * b0[j + 2]) + a1[j] * b1[j]) +       \
        a1[j + 1] * b1[j + 1]) +                                                                  \
       a1[j + 2] * b1[j + 2]) +                                                                   \
      a2[j] * b2[j]) +                                                                            \
     a2[j + 1] * b2[j + 1]) +                                                                     \
   a2[j + 2] * b2[j + 2])

struct Consts {
  float alpha, one_minus_alpha, c1, c2;
};

// The SSIM terms of one channel row (the operations of _photometric_forward, in its order).
// Fills, for every column, what the backward needs; the forward only keeps s0.
inline void ssim_row(const float* __restrict xr0, const float* __restrict xr1, const float* __restrict xr2,
                     const float* __restrict yr0, const float* __restrict yr1, const float* __restrict yr2,
                     const float* __restrict muy, const float* __restrict mu2, const float* __restrict sigy,
                     int64_t W, const Consts& k, float* __restrict mux_o, float* __restrict A_o,
                     float* __restrict Bn_o, float* __restrict Cd_o, float* __restrict Dd_o,
                     float* __restrict d_o, float* __restrict qq_o, float* __restrict s0_o) {
  for (int64_t j = 0; j < W; ++j) {
    const float mu_x = SUM9(xr0, xr1, xr2, j) / 9.0f;
    const float sx = SUM9P(xr0, xr0, xr1, xr1, xr2, xr2, j) / 9.0f;
    const float sxy = SUM9P(xr0, yr0, xr1, yr1, xr2, yr2, j) / 9.0f;
    const float p = mu_x * mu_x;
    const float sigma_x = sx - p;
    const float p2 = mu_x * muy[j];
    const float sigma_xy = sxy - p2;
    const float A = p2 * 2.0f + k.c1;
    const float Bn = sigma_xy * 2.0f + k.c2;
    const float n = A * Bn;
    const float Cd = (p + mu2[j]) + k.c1;
    const float Dd = (sigma_x + sigy[j]) + k.c2;
    const float d = Cd * Dd;
    const float qq = n / d;
    mux_o[j] = mu_x;
    A_o[j] = A;
    Bn_o[j] = Bn;
    Cd_o[j] = Cd;
    Dd_o[j] = Dd;
    d_o[j] = d;
    qq_o[j] = qq;
    s0_o[j] = (1.0f - qq) / 2.0f;
  }
}

// The backward's per-pixel chain on one row (the scalar operations of _PhotometricError.backward,
// in its order), writing -2a / 9, dL/dsigma_x / 9 and dL/dmu_x / 9 (the three 3x3 adjoints' inputs).
// The clamp rule is a template argument and the clamp's mask a branch-free select, so that the loop
// has no control flow and the compiler vectorises it (a runtime bool and && kept it scalar).
template <bool kInclusive>
inline void chain_row(const float* __restrict s0, const float* __restrict gr, const float* __restrict d,
                      const float* __restrict qq, const float* __restrict A, const float* __restrict Bn,
                      const float* __restrict Cd, const float* __restrict Dd, const float* __restrict mux,
                      const float* __restrict muy, int64_t W, float* __restrict F1, float* __restrict F2,
                      float* __restrict F3) {
  for (int64_t j = 0; j < W; ++j) {
    const float v = s0[j];
    const bool pass = kInclusive ? ((v >= 0.0f) & (v <= 1.0f)) : ((v > 0.0f) & (v < 1.0f));
    const float gj = gr[j];
    const float g_r = pass ? gj : 0.0f;
    const float u = g_r / d[j];
    const float g_d = (qq[j] / d[j]) * g_r;
    const float a = u * A[j];
    const float bb = u * Bn[j];
    const float g_Cd = g_d * Dd[j];
    const float g_Dd = g_d * Cd[j];
    const float m2 = mux[j] * 2.0f;
    const float two_mu_y = muy[j] * 2.0f;
    float g_mu = g_Cd * m2;
    g_mu = g_mu - bb * two_mu_y;
    g_mu = g_mu + a * two_mu_y;
    g_mu = g_mu - g_Dd * m2;
    F1[j] = a / -4.5f;
    F2[j] = g_Dd / 9.0f;
    F3[j] = g_mu / 9.0f;
  }
}

// One padded row of dL/dxp: sum9(-2a/9) yp, then + sum9(g_Dd/9) xp twice, then + sum9(g_mu/9)
// (autograd's order of the four uses of the padded input).
inline void adjoint_row(const float* __restrict a0, const float* __restrict a1, const float* __restrict a2,
                        const float* __restrict b0, const float* __restrict b1, const float* __restrict b2,
                        const float* __restrict c0, const float* __restrict c1, const float* __restrict c2,
                        const float* __restrict xq, const float* __restrict yq, int64_t Wp, float* __restrict out) {
  for (int64_t j = 0; j < Wp; ++j) {
    float v = SUM9(a0, a1, a2, j) * yq[j];
    const float t = SUM9(b0, b1, b2, j) * xq[j];
    v = (v + t) + t;
    out[j] = v + SUM9(c0, c1, c2, j);
  }
}

inline float clamp01(float v) {
  // torch.clamp(v, 0, 1): NaN stays NaN
  return std::isnan(v) ? v : (v < 0.0f ? 0.0f : (v > 1.0f ? 1.0f : v));
}

inline float sgn(float t) { return t > 0.0f ? 1.0f : (t < 0.0f ? -1.0f : (t == 0.0f ? 0.0f : t)); }

void check(const torch::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == torch::kFloat32 && t.is_contiguous(),
              "photometric kernel: ", name, " must be a contiguous float32 CPU tensor");
}

struct Shapes {
  int64_t B, C, H, W;
};

Shapes shapes(const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& yp, const torch::Tensor& mu_y,
              const torch::Tensor& mu2, const torch::Tensor& sigma_y) {
  check(x, "x");
  check(y, "y");
  check(yp, "yp");
  check(mu_y, "mu_y");
  check(mu2, "mu2");
  check(sigma_y, "sigma_y");
  TORCH_CHECK(x.dim() == 4, "photometric kernel: x must be (B,C,H,W)");
  Shapes s{x.size(0), x.size(1), x.size(2), x.size(3)};
  for (const auto* t : {&y, &mu_y, &mu2, &sigma_y})
    TORCH_CHECK(t->sizes() == x.sizes(), "photometric kernel: target statistics must have x's shape");
  TORCH_CHECK(s.H >= 2 && s.W >= 2, "photometric kernel: reflection padding needs H, W >= 2");
  TORCH_CHECK(yp.dim() == 4 && yp.size(0) == s.B && yp.size(1) == s.C && yp.size(2) == s.H + 2 &&
                  yp.size(3) == s.W + 2,
              "photometric kernel: the padded target must be (B,C,H+2,W+2)");
  return s;
}

Consts consts(double alpha, double c1, double c2) {
  // torch casts a Python scalar to the tensor's float32 before a float32 op
  return Consts{static_cast<float>(alpha), static_cast<float>(1.0 - alpha), static_cast<float>(c1),
                static_cast<float>(c2)};
}

}  // namespace

// One row of the reflection-padded plane (what F.pad(x, (1, 1, 1, 1), mode="reflect") holds at
// padded row r): source row reflect(r - 1), its columns 1, 0 .. W-1, W-2.
inline void pad_row(const float* __restrict plane, int64_t r, int64_t H, int64_t W, float* __restrict dst) {
  const int64_t sr = r == 0 ? 1 : (r == H + 1 ? H - 2 : r - 1);
  const float* row = plane + sr * W;
  dst[0] = row[1];
  for (int64_t q = 0; q < W; ++q) dst[q + 1] = row[q];
  dst[W + 1] = row[W - 2];
}

// A per-thread scratch buffer that persists between calls (the kernel runs some ten times per
// step; fresh multi-megabyte buffers would be page-faulted in each time).
float* scratch(size_t n) {
  thread_local std::vector<float> buf;
  if (buf.size() < n) buf.resize(n);
  return buf.data();
}

// (B,1,H,W) error of x against the target y given by its statistics.
torch::Tensor photometric_forward(torch::Tensor x, torch::Tensor y, torch::Tensor yp, torch::Tensor mu_y,
                                  torch::Tensor mu2, torch::Tensor sigma_y, double alpha, double c1, double c2) {
  const Shapes s = shapes(x, y, yp, mu_y, mu2, sigma_y);
  const Consts k = consts(alpha, c1, c2);
  const int64_t B = s.B, C = s.C, H = s.H, W = s.W, Wp = W + 2, HW = H * W, HWp = (H + 2) * Wp;
  auto out = torch::empty({B, 1, H, W}, x.options());
  const float *X = x.data_ptr<float>(), *Y = y.data_ptr<float>(), *YP = yp.data_ptr<float>(),
              *MU = mu_y.data_ptr<float>(), *M2 = mu2.data_ptr<float>(), *SG = sigma_y.data_ptr<float>();
  float* O = out.data_ptr<float>();
  at::parallel_for(0, B * H, 8, [&](int64_t begin, int64_t end) {
    float* buf = scratch(10 * W + 3 * Wp);
    float *mux = buf, *A = mux + W, *Bn = A + W, *Cd = Bn + W, *Dd = Cd + W, *d = Dd + W, *qq = d + W,
          *s0 = qq + W, *acc_s = s0 + W, *acc_l = acc_s + W, *xr = acc_l + W;
    for (int64_t bi = begin; bi < end; ++bi) {
      const int64_t b = bi / H, i = bi % H;
      for (int64_t c = 0; c < C; ++c) {
        const float* xplane = X + (b * C + c) * HW;
        for (int64_t r = 0; r < 3; ++r) pad_row(xplane, i + r, H, W, xr + r * Wp);
        const float* yr = YP + (b * C + c) * HWp + i * Wp;
        const int64_t o = (b * C + c) * HW + i * W;
        ssim_row(xr, xr + Wp, xr + 2 * Wp, yr, yr + Wp, yr + 2 * Wp, MU + o, M2 + o, SG + o, W, k, mux, A, Bn, Cd,
                 Dd, d, qq, s0);
        const float* xo = X + o;
        const float* yo = Y + o;
        if (c == 0) {
          for (int64_t j = 0; j < W; ++j) {
            acc_s[j] = clamp01(s0[j]);
            acc_l[j] = std::fabs(xo[j] - yo[j]);
          }
        } else {
          for (int64_t j = 0; j < W; ++j) {
            acc_s[j] = acc_s[j] + clamp01(s0[j]);
            acc_l[j] = acc_l[j] + std::fabs(xo[j] - yo[j]);
          }
        }
      }
      float* orow = O + b * HW + i * W;
      const float fc = static_cast<float>(C);
      for (int64_t j = 0; j < W; ++j)
        orow[j] = (acc_s[j] / fc) * k.alpha + (acc_l[j] / fc) * k.one_minus_alpha;
    }
  });
  return out;
}

// dL/dx for the upstream gradient g (B,1,H,W), the operations of _PhotometricError.backward in
// its order: per pixel the scalar chain, then the three 3x3 adjoints (zero-framed), then the
// reflection padding's adjoint (each padded position added to its source pixel in raster order,
// as aten's reflection_pad2d_backward does), then the L1 term. Each channel plane is independent
// (only the upstream gradient is shared), so a thread takes whole planes.
torch::Tensor photometric_backward(torch::Tensor g, torch::Tensor x, torch::Tensor y, torch::Tensor yp,
                                   torch::Tensor mu_y, torch::Tensor mu2, torch::Tensor sigma_y, double alpha,
                                   double c1, double c2, bool clamp_inclusive) {
  const Shapes s = shapes(x, y, yp, mu_y, mu2, sigma_y);
  check(g, "g");
  TORCH_CHECK(g.dim() == 4 && g.size(0) == s.B && g.size(1) == 1 && g.size(2) == s.H && g.size(3) == s.W,
              "photometric kernel: g must be (B,1,H,W)");
  const Consts k = consts(alpha, c1, c2);
  const int64_t B = s.B, C = s.C, H = s.H, W = s.W, Wp = W + 2, HW = H * W, HWp = (H + 2) * Wp;
  const int64_t W4 = W + 4, HW4 = (H + 4) * W4;
  const float *G = g.data_ptr<float>(), *X = x.data_ptr<float>(), *Y = y.data_ptr<float>(),
              *YP = yp.data_ptr<float>(), *MU = mu_y.data_ptr<float>(), *M2 = mu2.data_ptr<float>(),
              *SG = sigma_y.data_ptr<float>();
  auto gx = torch::empty_like(x);
  float* GX = gx.data_ptr<float>();
  at::parallel_for(0, B * C, 1, [&](int64_t begin, int64_t end) {
    float* buf = scratch(2 * HWp + 3 * HW4 + 9 * W);
    float *xpl = buf, *gxp = xpl + HWp, *P1 = gxp + HWp, *P2 = P1 + HW4, *P3 = P2 + HW4, *rowb = P3 + HW4;
    float *mux = rowb, *A = mux + W, *Bn = A + W, *Cd = Bn + W, *Dd = Cd + W, *d = Dd + W, *qq = d + W,
          *s0 = qq + W, *gr = s0 + W;
    // the zero frames of the three adjoint inputs (-2a / 9, dL/dsigma_x / 9, dL/dmu_x / 9)
    for (float* P : {P1, P2, P3}) {
      std::fill(P, P + 2 * W4, 0.0f);
      std::fill(P + (H + 2) * W4, P + HW4, 0.0f);
      for (int64_t r = 2; r < H + 2; ++r) {
        P[r * W4] = P[r * W4 + 1] = 0.0f;
        P[r * W4 + W + 2] = P[r * W4 + W + 3] = 0.0f;
      }
    }
    for (int64_t p = begin; p < end; ++p) {
      const int64_t b = p / C;
      const float* xplane = X + p * HW;
      for (int64_t r = 0; r < H + 2; ++r) pad_row(xplane, r, H, W, xpl + r * Wp);
      const float* ypl = YP + p * HWp;
      for (int64_t i = 0; i < H; ++i) {
        const float* grow = G + b * HW + i * W;
        // autograd's g * alpha, / 3 (the channel mean's expand), / 2, on the (B,1,H,W) gradient
        for (int64_t j = 0; j < W; ++j) gr[j] = ((grow[j] * k.alpha) / 3.0f) / 2.0f;
        const float* xr = xpl + i * Wp;
        const float* yr = ypl + i * Wp;
        const int64_t o = p * HW + i * W;
        const float* muy = MU + o;
        ssim_row(xr, xr + Wp, xr + 2 * Wp, yr, yr + Wp, yr + 2 * Wp, muy, M2 + o, SG + o, W, k, mux, A, Bn, Cd,
                 Dd, d, qq, s0);
        const int64_t fo = (i + 2) * W4 + 2;
        if (clamp_inclusive)
          chain_row<true>(s0, gr, d, qq, A, Bn, Cd, Dd, mux, muy, W, P1 + fo, P2 + fo, P3 + fo);
        else
          chain_row<false>(s0, gr, d, qq, A, Bn, Cd, Dd, mux, muy, W, P1 + fo, P2 + fo, P3 + fo);
      }
      for (int64_t r = 0; r < H + 2; ++r)
        adjoint_row(P1 + r * W4, P1 + (r + 1) * W4, P1 + (r + 2) * W4, P2 + r * W4, P2 + (r + 1) * W4,
                    P2 + (r + 2) * W4, P3 + r * W4, P3 + (r + 1) * W4, P3 + (r + 2) * W4, xpl + r * Wp,
                    ypl + r * Wp, Wp, gxp + r * Wp);
      // reflection_pad2d_backward: padded (r, q) -> pixel (reflect(r - 1), reflect(q - 1)), added
      // onto zeros in raster order
      float* gxl = GX + p * HW;
      std::fill(gxl, gxl + HW, 0.0f);
      for (int64_t r = 0; r < H + 2; ++r) {
        const int64_t ir = r == 0 ? 1 : (r == H + 1 ? H - 2 : r - 1);
        const float* src = gxp + r * Wp;
        float* dst = gxl + ir * W;
        dst[1] += src[0];
        for (int64_t q = 1; q <= W; ++q) dst[q - 1] += src[q];
        dst[W - 2] += src[W + 1];
      }
      // + sgn(x - y) * ((g (1 - alpha)) / 3), the L1 term
      const float *xo = X + p * HW, *yo = Y + p * HW, *go = G + b * HW;
      for (int64_t q = 0; q < HW; ++q) gxl[q] = gxl[q] + sgn(xo[q] - yo[q]) * ((go[q] * k.one_minus_alpha) / 3.0f);
    }
  });
  return gx;
}

// ---------------------------------------------------------------------------------------------
// Eq. (1)'s rigid warp up to grid_sample's grid, and its gradient (issue #17). The forward is the
// chain of dcpi.geometry.rigid_flow (backproject, transform_points, project: the _Project kernel)
// and of dcpi.geometry.warp (p = grid + flow, then dcpi._kernels._sample_grid), per pixel in one
// pass; the backward is autograd's chain through _SampleGrid, _Project, bmm and the back-projection's
// product, also in one pass, the forward recomputed. Every element goes through the same float32
// operations in the same order as there: the 3x3 products as torch.bmm computes them for a 3x3
// left factor, (a0 b0 + a1 b1) + a2 b2 of separately rounded products, and a sum over three
// channels left to right (tests/test_fused_kernel.py compares them at a stated tolerance). Only the reductions over
// pixels (the pose's gradient: bmm and sum) stay in torch, on the gX and P this writes.
namespace {

struct Cam {
  float R[9], t[3], K[9];
};

Cam cam_of(const float* R, const float* t, const float* K, int64_t b) {
  Cam c;
  for (int q = 0; q < 9; ++q) c.R[q] = R[b * 9 + q], c.K[q] = K[b * 9 + q];
  for (int q = 0; q < 3; ++q) c.t[q] = t[b * 3 + q];
  return c;
}

// The forward's per-pixel quantities: the back-projected point P, the projection's z_safe, valid
// and pixel, and the sampling coordinate q before the clamp (clamp2_nan, clamp2_pass).
struct Px {
  float P0, P1, P2, zs, pu, pv, qu, qv;
  bool valid;
};

inline Px rigid_px(float d, float r0, float r1, float r2, const Cam& c, float md, float fj, float fi, float sw,
                   float sh) {
  Px o;
  o.P0 = r0 * d;
  o.P1 = r1 * d;
  o.P2 = r2 * d;
  const float X0 = ((c.R[0] * o.P0 + c.R[1] * o.P1) + c.R[2] * o.P2) + c.t[0];
  const float X1 = ((c.R[3] * o.P0 + c.R[4] * o.P1) + c.R[5] * o.P2) + c.t[1];
  const float X2 = ((c.R[6] * o.P0 + c.R[7] * o.P1) + c.R[8] * o.P2) + c.t[2];
  const float x0 = (c.K[0] * X0 + c.K[1] * X1) + c.K[2] * X2;
  const float x1 = (c.K[3] * X0 + c.K[4] * X1) + c.K[5] * X2;
  const float z = (c.K[6] * X0 + c.K[7] * X1) + c.K[8] * X2;
  o.valid = z > md;
  o.zs = o.valid ? z : md;
  o.pu = x0 / o.zs;
  o.pv = x1 / o.zs;
  // flow = pix - grid; p = grid + flow; q = p * 2 / (n - 1) - 1
  o.qu = ((fj + (o.pu - fj)) * 2.0f) / sw - 1.0f;
  o.qv = ((fi + (o.pv - fi)) * 2.0f) / sh - 1.0f;
  return o;
}

inline float clamp2_nan(float q) {
  // clamp(q, -2, 2) (NaN stays NaN), then nan_to_num(nan=-2)
  if (std::isnan(q)) return -2.0f;
  return q < -2.0f ? -2.0f : (q > 2.0f ? 2.0f : q);
}

// The clamp's gradient mask; the rule a template argument and the test branch-free, so that the
// backward's loop has no control flow and vectorises (as chain_row).
template <bool kInclusive>
inline bool clamp2_pass(float q) {
  return kInclusive ? ((q >= -2.0f) & (q <= 2.0f)) : ((q > -2.0f) & (q < 2.0f));
}

// One row of the backward (see rigid_grid_backward).
template <bool kInclusive>
inline void rigid_backward_row(const float* __restrict d, const float* __restrict r0, const float* __restrict r1,
                               const float* __restrict r2, const float* __restrict gr, const Cam& c, float md,
                               float fi, float sw, float sh, int64_t W, float* __restrict gx0,
                               float* __restrict gx1, float* __restrict gx2, float* __restrict p0,
                               float* __restrict p1, float* __restrict p2, float* __restrict gd) {
  for (int64_t j = 0; j < W; ++j) {
    const Px o = rigid_px(d[j], r0[j], r1[j], r2[j], c, md, static_cast<float>(j), fi, sw, sh);
    const float g0 = gr[2 * j], g1 = gr[2 * j + 1];
    // _SampleGrid's backward: where(mask, g, 0) / (n - 1) * 2
    const float gu = ((clamp2_pass<kInclusive>(o.qu) ? g0 : 0.0f) / sw) * 2.0f;
    const float gv = ((clamp2_pass<kInclusive>(o.qv) ? g1 : 0.0f) / sh) * 2.0f;
    // _Project's backward: g / z; -(sum_c (pix_c / z) g_c) where valid; then K^T
    const float a0 = gu / o.zs, a1 = gv / o.zs;
    const float q = (o.pu / o.zs) * gu + (o.pv / o.zs) * gv;
    const float a2 = o.valid ? -q : 0.0f;
    const float X0 = (c.K[0] * a0 + c.K[3] * a1) + c.K[6] * a2;
    const float X1 = (c.K[1] * a0 + c.K[4] * a1) + c.K[7] * a2;
    const float X2 = (c.K[2] * a0 + c.K[5] * a1) + c.K[8] * a2;
    // transform_points' backward for the points: R^T dL/dX; the back-projection's: sum_c g_c rays_c
    const float P0 = (c.R[0] * X0 + c.R[3] * X1) + c.R[6] * X2;
    const float P1 = (c.R[1] * X0 + c.R[4] * X1) + c.R[7] * X2;
    const float P2 = (c.R[2] * X0 + c.R[5] * X1) + c.R[8] * X2;
    gx0[j] = X0;
    gx1[j] = X1;
    gx2[j] = X2;
    p0[j] = o.P0;
    p1[j] = o.P1;
    p2[j] = o.P2;
    gd[j] = (P0 * r0[j] + P1 * r1[j]) + P2 * r2[j];
  }
}

struct RigidArgs {
  int64_t B, H, W;
};

RigidArgs rigid_args(const torch::Tensor& depth, const torch::Tensor& rays, const torch::Tensor& R,
                     const torch::Tensor& t, const torch::Tensor& K) {
  check(depth, "depth");
  check(rays, "rays");
  check(R, "R");
  check(t, "t");
  check(K, "K");
  TORCH_CHECK(depth.dim() == 4 && depth.size(1) == 1, "rigid grid: depth must be (B,1,H,W)");
  const int64_t B = depth.size(0), H = depth.size(2), W = depth.size(3);
  TORCH_CHECK(rays.dim() == 3 && rays.size(0) == B && rays.size(1) == 3 && rays.size(2) == H * W,
              "rigid grid: rays must be (B,3,H*W)");
  TORCH_CHECK(R.dim() == 3 && R.size(0) == B && R.size(1) == 3 && R.size(2) == 3, "rigid grid: R must be (B,3,3)");
  TORCH_CHECK(K.dim() == 3 && K.size(0) == B && K.size(1) == 3 && K.size(2) == 3, "rigid grid: K must be (B,3,3)");
  TORCH_CHECK(t.dim() == 2 && t.size(0) == B && t.size(1) == 3, "rigid grid: t must be (B,3)");
  return RigidArgs{B, H, W};
}

}  // namespace

// grid_sample's grid, as (B,2,H,W) (the caller permutes it to (B,H,W,2), as _sample_grid does).
torch::Tensor rigid_grid_forward(torch::Tensor depth, torch::Tensor rays, torch::Tensor R, torch::Tensor t,
                                 torch::Tensor K, double min_depth) {
  const RigidArgs a = rigid_args(depth, rays, R, t, K);
  const int64_t H = a.H, W = a.W, N = H * W;
  auto grid = torch::empty({a.B, 2, H, W}, depth.options());
  const float *D = depth.data_ptr<float>(), *RY = rays.data_ptr<float>(), *RR = R.data_ptr<float>(),
              *TT = t.data_ptr<float>(), *KK = K.data_ptr<float>();
  float* G = grid.data_ptr<float>();
  const float md = static_cast<float>(min_depth), sw = static_cast<float>(std::max<int64_t>(W - 1, 1)),
              sh = static_cast<float>(std::max<int64_t>(H - 1, 1));
  at::parallel_for(0, a.B * H, 8, [&](int64_t begin, int64_t end) {
    for (int64_t bi = begin; bi < end; ++bi) {
      const int64_t b = bi / H, i = bi % H;
      const Cam c = cam_of(RR, TT, KK, b);
      const float* d = D + b * N + i * W;
      const float *r0 = RY + b * 3 * N + i * W, *r1 = r0 + N, *r2 = r1 + N;
      float *gu = G + b * 2 * N + i * W, *gv = gu + N;
      const float fi = static_cast<float>(i);
      for (int64_t j = 0; j < W; ++j) {
        const Px o = rigid_px(d[j], r0[j], r1[j], r2[j], c, md, static_cast<float>(j), fi, sw, sh);
        gu[j] = clamp2_nan(o.qu);
        gv[j] = clamp2_nan(o.qv);
      }
    }
  });
  return grid;
}

// From grid_sample's gradient g (B,H,W,2): [dL/dX (B,3,N), P (B,3,N), dL/ddepth (B,1,H,W)]. The
// pose's gradient is dL/dX P^T (bmm) for R and the sum of dL/dX over pixels for t, as autograd has it.
std::vector<torch::Tensor> rigid_grid_backward(torch::Tensor g, torch::Tensor depth, torch::Tensor rays,
                                               torch::Tensor R, torch::Tensor t, torch::Tensor K, double min_depth,
                                               bool clamp_inclusive) {
  const RigidArgs a = rigid_args(depth, rays, R, t, K);
  check(g, "g");
  const int64_t H = a.H, W = a.W, N = H * W;
  TORCH_CHECK(g.dim() == 4 && g.size(0) == a.B && g.size(1) == H && g.size(2) == W && g.size(3) == 2,
              "rigid grid: g must be (B,H,W,2)");
  auto gX = torch::empty({a.B, 3, N}, depth.options());
  auto P = torch::empty({a.B, 3, N}, depth.options());
  auto gD = torch::empty_like(depth);
  const float *GG = g.data_ptr<float>(), *D = depth.data_ptr<float>(), *RY = rays.data_ptr<float>(),
              *RR = R.data_ptr<float>(), *TT = t.data_ptr<float>(), *KK = K.data_ptr<float>();
  float *GX = gX.data_ptr<float>(), *PP = P.data_ptr<float>(), *GD = gD.data_ptr<float>();
  const float md = static_cast<float>(min_depth), sw = static_cast<float>(std::max<int64_t>(W - 1, 1)),
              sh = static_cast<float>(std::max<int64_t>(H - 1, 1));
  at::parallel_for(0, a.B * H, 8, [&](int64_t begin, int64_t end) {
    for (int64_t bi = begin; bi < end; ++bi) {
      const int64_t b = bi / H, i = bi % H, o0 = i * W;
      const Cam c = cam_of(RR, TT, KK, b);
      const float* d = D + b * N + o0;
      const float *r0 = RY + b * 3 * N + o0, *r1 = r0 + N, *r2 = r1 + N;
      const float* gr = GG + (b * N + o0) * 2;
      float *gx0 = GX + b * 3 * N + o0, *gx1 = gx0 + N, *gx2 = gx1 + N;
      float *p0 = PP + b * 3 * N + o0, *p1 = p0 + N, *p2 = p1 + N;
      float* gd = GD + b * N + o0;
      const float fi = static_cast<float>(i);
      if (clamp_inclusive)
        rigid_backward_row<true>(d, r0, r1, r2, gr, c, md, fi, sw, sh, W, gx0, gx1, gx2, p0, p1, p2, gd);
      else
        rigid_backward_row<false>(d, r0, r1, r2, gr, c, md, fi, sw, sh, W, gx0, gx1, gx2, p0, p1, p2, gd);
    }
  });
  return {gX, P, gD};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &photometric_forward, "eq. (2) per-pair error (CPU, fused)");
  m.def("backward", &photometric_backward, "its gradient with respect to x (CPU, fused)");
  m.def("rigid_grid_forward", &rigid_grid_forward, "eq. (1)'s rigid warp: grid_sample's grid (CPU, fused)");
  m.def("rigid_grid_backward", &rigid_grid_backward, "its gradient (CPU, fused)");
}
