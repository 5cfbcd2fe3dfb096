// The fused selective scan as an autograd function: tch has no way to give an op its own
// backward, so this file defines one with libtorch's `torch::autograd::Function` and leaves the
// arithmetic to the Rust kernels in hmf/src/scan (passed in as function pointers, so nothing
// here links against Rust symbols). Inputs are float32 CPU tensors; shapes are checked here.
// It also lends the kernels libtorch's own thread pool (hmf_parallel_rows).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cstring>
#include <utility>
#include <exception>

namespace {

// delta, x [B, L, ED], a_t [N, ED], b, c [B, L, N] -> y [B, L, ED]
using ScanForward = int (*)(const float* delta, const float* x, const float* a_t, const float* b,
                            const float* c, float* y, int64_t batch, int64_t l, int64_t ed,
                            int64_t n);
// ... and dy [B, L, ED] -> d delta, d x [B, L, ED], d a_t [N, ED], d b, d c [B, L, N]
using ScanBackward = int (*)(const float* delta, const float* x, const float* a_t,
                             const float* b, const float* c, const float* dy, float* d_delta,
                             float* d_x, float* d_a_t, float* d_b, float* d_c, int64_t batch,
                             int64_t l, int64_t ed, int64_t n);

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

// The shapes, kinds and devices every scan takes.
void check_scan_inputs(const at::Tensor& delta, const at::Tensor& x, const at::Tensor& a,
                       const at::Tensor& b, const at::Tensor& c) {
    TORCH_CHECK(delta.dim() == 3 && a.dim() == 2 && b.dim() == 3, "selective scan: delta and x [B, L, ED], A [ED, N], B and C [B, L, N]");
    const int64_t batch = delta.size(0), l = delta.size(1), ed = delta.size(2), n = a.size(1);
    TORCH_CHECK(x.sizes() == delta.sizes(), "selective scan: x ", x.sizes(), " is not delta's ", delta.sizes());
    TORCH_CHECK(a.size(0) == ed, "selective scan: A has ", a.size(0), " channels, delta ", ed);
    TORCH_CHECK(b.sizes() == at::IntArrayRef({batch, l, n}) && c.sizes() == b.sizes(), "selective scan: B ", b.sizes(), " and C ", c.sizes(), " are not [", batch, ", ", l, ", ", n, "]");
    for (const at::Tensor* t : {&delta, &x, &a, &b, &c}) {
      TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(), "selective scan: float32 CPU tensors only");
    }
}

struct SelectiveScan : public torch::autograd::Function<SelectiveScan> {
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& delta, const at::Tensor& x,
                            const at::Tensor& a, const at::Tensor& b, const at::Tensor& c,
                            int64_t forward_fn, int64_t backward_fn) {
    check_scan_inputs(delta, x, a, b, c);
    const int64_t batch = delta.size(0), l = delta.size(1), ed = delta.size(2), n = a.size(1);
    at::Tensor d = delta.contiguous(), xs = x.contiguous(), a_t = a.t().contiguous(),
               bs = b.contiguous(), cs = c.contiguous();
    at::Tensor y = at::empty({batch, l, ed}, d.options());
    int status = reinterpret_cast<ScanForward>(forward_fn)(
        d.data_ptr<float>(), xs.data_ptr<float>(), a_t.data_ptr<float>(), bs.data_ptr<float>(),
        cs.data_ptr<float>(), y.data_ptr<float>(), batch, l, ed, n);
    TORCH_CHECK(status == 0, "selective scan: the forward kernel failed");
    ctx->save_for_backward({d, xs, a_t, bs, cs});
    ctx->saved_data["backward"] = backward_fn;
    return y;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    auto saved = ctx->get_saved_variables();
    const at::Tensor &d = saved[0], &xs = saved[1], &a_t = saved[2], &bs = saved[3],
                     &cs = saved[4];
    const int64_t batch = d.size(0), l = d.size(1), ed = d.size(2), n = a_t.size(0);
    at::Tensor dy = grads[0].to(at::kFloat).contiguous();
    at::Tensor d_delta = at::empty_like(d), d_x = at::empty_like(xs),
               d_a_t = at::empty_like(a_t), d_b = at::empty_like(bs), d_c = at::empty_like(cs);
    auto backward_fn = reinterpret_cast<ScanBackward>(ctx->saved_data["backward"].toInt());
    int status = backward_fn(d.data_ptr<float>(), xs.data_ptr<float>(), a_t.data_ptr<float>(),
                             bs.data_ptr<float>(), cs.data_ptr<float>(), dy.data_ptr<float>(),
                             d_delta.data_ptr<float>(), d_x.data_ptr<float>(),
                             d_a_t.data_ptr<float>(), d_b.data_ptr<float>(),
                             d_c.data_ptr<float>(), batch, l, ed, n);
    TORCH_CHECK(status == 0, "selective scan: the backward kernel failed");
    return {d_delta, d_x, d_a_t.t(), d_b, d_c, at::Tensor(), at::Tensor()};
  }
};

// SiLU(causal depthwise conv(x)): x [B, L, ED] read in place where its channels are
// contiguous (in_proj's output's x half: a token's row `width` = 2 ED apart), the weight
// [ED, 1, K], the bias [ED].
using ConvForward = int (*)(const float* x, int64_t width, const float* w_t, const float* bias,
                            float* y, int64_t batch, int64_t l, int64_t ed, int64_t k);
using ConvBackward = int (*)(const float* x, int64_t width, const float* w_t,
                             const float* bias, const float* dy, float* d_x, float* d_w_t,
                             float* d_bias, int64_t batch, int64_t l, int64_t ed, int64_t k);

// x itself where its rows can be read in place, else a contiguous copy; and the row width.
std::pair<at::Tensor, int64_t> conv_rows(const at::Tensor& x) {
  if (x.stride(2) == 1 && x.stride(1) >= x.size(2) && x.stride(0) == x.size(1) * x.stride(1)) {
    return {x, x.stride(1)};
  }
  at::Tensor c = x.contiguous();
  return {c, c.size(2)};
}

struct ConvSilu : public torch::autograd::Function<ConvSilu> {
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& x, const at::Tensor& weight,
                            const at::Tensor& bias, int64_t forward_fn, int64_t backward_fn) {
    TORCH_CHECK(x.dim() == 3 && weight.dim() == 3 && weight.size(1) == 1 && bias.dim() == 1,
                "conv: x [B, L, ED], weight [ED, 1, K], bias [ED]");
    const int64_t batch = x.size(0), l = x.size(1), ed = x.size(2), k = weight.size(2);
    TORCH_CHECK(weight.size(0) == ed && bias.size(0) == ed, "conv: weight ", weight.sizes(),
                " and bias ", bias.sizes(), " do not match x's ", ed, " channels");
    for (const at::Tensor* t : {&x, &weight, &bias}) {
      TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(), "conv: float32 CPU tensors only");
    }
    auto [xs, width] = conv_rows(x);
    at::Tensor w_t = weight.squeeze(1).t().contiguous(), bs = bias.contiguous();
    at::Tensor y = at::empty({batch, l, ed}, x.options().memory_format(at::MemoryFormat::Contiguous));
    int status = reinterpret_cast<ConvForward>(forward_fn)(
        xs.data_ptr<float>(), width, w_t.data_ptr<float>(), bs.data_ptr<float>(),
        y.data_ptr<float>(), batch, l, ed, k);
    TORCH_CHECK(status == 0, "conv: the forward kernel failed");
    ctx->save_for_backward({xs, w_t, bs});
    ctx->saved_data["width"] = width;
    ctx->saved_data["backward"] = backward_fn;
    return y;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    auto saved = ctx->get_saved_variables();
    const at::Tensor &xs = saved[0], &w_t = saved[1], &bs = saved[2];
    const int64_t batch = xs.size(0), l = xs.size(1), ed = xs.size(2), k = w_t.size(0);
    const int64_t width = ctx->saved_data["width"].toInt();
    at::Tensor dy = grads[0].to(at::kFloat).contiguous();
    at::Tensor d_x = at::empty({batch, l, ed}, dy.options()), d_w_t = at::empty_like(w_t),
               d_bias = at::empty_like(bs);
    auto backward_fn = reinterpret_cast<ConvBackward>(ctx->saved_data["backward"].toInt());
    int status = backward_fn(xs.data_ptr<float>(), width, w_t.data_ptr<float>(),
                             bs.data_ptr<float>(), dy.data_ptr<float>(), d_x.data_ptr<float>(),
                             d_w_t.data_ptr<float>(), d_bias.data_ptr<float>(), batch, l, ed, k);
    TORCH_CHECK(status == 0, "conv: the backward kernel failed");
    return {d_x, d_w_t.t().unsqueeze(1), d_bias, at::Tensor(), at::Tensor()};
  }
};

void write_error(const char* what, char* err, size_t err_len) {
  if (err_len == 0) return;
  std::strncpy(err, what, err_len - 1);
  err[err_len - 1] = '\0';
}

}  // namespace

// body(ctx, begin, end) over [0, rows) split by at::parallel_for: on libtorch's OpenMP
// threads, which would otherwise spin beside threads of our own and take their cores.
extern "C" int hmf_parallel_rows(int64_t rows, int64_t grain, void (*body)(void*, int64_t, int64_t),
                                 void* ctx, char* err, size_t err_len) {
  try {
    at::parallel_for(0, rows, grain, [&](int64_t begin, int64_t end) { body(ctx, begin, end); });
    return 0;
  } catch (const std::exception& e) {
    write_error(e.what(), err, err_len);
    return 1;
  }
}

// y = scan(delta, x, A, B, C) with a backward; 0 and *out set, or 1 and the message in err.
extern "C" int hmf_selective_scan(const at::Tensor* delta, const at::Tensor* x, const at::Tensor* a,
                                  const at::Tensor* b, const at::Tensor* c, int64_t forward_fn,
                                  int64_t backward_fn, at::Tensor** out, char* err,
                                  size_t err_len) {
  try {
    *out = new at::Tensor(SelectiveScan::apply(*delta, *x, *a, *b, *c, forward_fn, backward_fn));
    return 0;
  } catch (const std::exception& e) {
    write_error(e.what(), err, err_len);
    return 1;
  }
}

// SiLU(causal depthwise conv(x)) with a backward; as hmf_selective_scan.
extern "C" int hmf_conv_silu(const at::Tensor* x, const at::Tensor* weight, const at::Tensor* bias,
                             int64_t forward_fn, int64_t backward_fn, at::Tensor** out, char* err,
                             size_t err_len) {
  try {
    *out = new at::Tensor(ConvSilu::apply(*x, *weight, *bias, forward_fn, backward_fn));
    return 0;
  } catch (const std::exception& e) {
    write_error(e.what(), err, err_len);
    return 1;
  }
}

// Whether libtorch records operations for autograd on this thread (tch does not expose it):
// the fused sampling kernels apply only where it does not.
extern "C" int hmf_grad_mode_enabled() { return at::GradMode::is_enabled() ? 1 : 0; }
