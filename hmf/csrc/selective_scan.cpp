// The fused selective scan as an autograd function: tch has no way to give an op its own
// backward, so this file defines one with libtorch's `torch::autograd::Function` and leaves the
// arithmetic to the Rust kernels in hmf/src/scan (passed in as function pointers, so nothing
// here links against Rust symbols). Inputs are float32 CPU tensors; shapes are checked here.
// It also lends the kernels libtorch's own thread pool (hmf_parallel_rows).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cstring>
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

struct SelectiveScan : public torch::autograd::Function<SelectiveScan> {
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& delta, const at::Tensor& x,
                            const at::Tensor& a, const at::Tensor& b, const at::Tensor& c,
                            int64_t forward_fn, int64_t backward_fn) {
    TORCH_CHECK(delta.dim() == 3 && a.dim() == 2 && b.dim() == 3, "selective scan: delta and x [B, L, ED], A [ED, N], B and C [B, L, N]");
    const int64_t batch = delta.size(0), l = delta.size(1), ed = delta.size(2), n = a.size(1);
    TORCH_CHECK(x.sizes() == delta.sizes(), "selective scan: x ", x.sizes(), " is not delta's ", delta.sizes());
    TORCH_CHECK(a.size(0) == ed, "selective scan: A has ", a.size(0), " channels, delta ", ed);
    TORCH_CHECK(b.sizes() == at::IntArrayRef({batch, l, n}) && c.sizes() == b.sizes(), "selective scan: B ", b.sizes(), " and C ", c.sizes(), " are not [", batch, ", ", l, ", ", n, "]");
    for (const at::Tensor* t : {&delta, &x, &a, &b, &c}) {
      TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(), "selective scan: float32 CPU tensors only");
    }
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

// Whether libtorch records operations for autograd on this thread (tch does not expose it):
// the fused sampling kernels apply only where it does not.
extern "C" int hmf_grad_mode_enabled() { return at::GradMode::is_enabled() ? 1 : 0; }
