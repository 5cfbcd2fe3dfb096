// The LSTM cell's pointwise half as one autograd node: i, f, g, o = sigmoid, sigmoid, tanh,
// sigmoid of the four gate blocks, c' = f c + i g, h' = o tanh(c'). libtorch would record nine
// ops and run about twenty elementwise passes forward and backward; tch cannot give an op its
// own backward, so this file defines one with `torch::autograd::Function` and leaves the
// arithmetic to the Rust kernels in rulstm/src/cell.rs (passed in as function pointers, so
// nothing here links against Rust symbols). Rows are split over libtorch's threads.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/autograd/custom_function.h>

#include <algorithm>
#include <cstring>
#include <exception>

namespace {

// gates [rows, 4H], c [rows, H] -> h', c', tanh(c') [rows, H], the activations [rows, 4H];
// rows begin..end of each.
using CellForward = int (*)(const float* gates, const float* c, float* h_out, float* c_out,
                            float* act, float* tanh_c, int64_t hidden, int64_t begin,
                            int64_t end);
// ... and dh', dc' (either may be null: no gradient) -> d gates [rows, 4H], dc [rows, H]
using CellBackward = int (*)(const float* act, const float* c, const float* tanh_c,
                             const float* dh, const float* dc, float* d_gates, float* d_c,
                             int64_t hidden, int64_t begin, int64_t end);

// At least this many gate values a thread: below, starting threads costs more than it saves.
constexpr int64_t kParallelValues = 1 << 15;

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

int64_t grain_rows(int64_t hidden) { return std::max<int64_t>(1, kParallelValues / (4 * hidden)); }

struct LstmCell : public torch::autograd::Function<LstmCell> {
  static variable_list forward(AutogradContext* ctx, const at::Tensor& gates, const at::Tensor& c,
                               int64_t forward_fn, int64_t backward_fn) {
    TORCH_CHECK(gates.dim() == 2 && c.dim() == 2, "lstm cell: gates [rows, 4H], c [rows, H]");
    const int64_t rows = c.size(0), hidden = c.size(1);
    TORCH_CHECK(gates.size(0) == rows && gates.size(1) == 4 * hidden, "lstm cell: gates ",
                gates.sizes(), " do not match c ", c.sizes());
    for (const at::Tensor* t : {&gates, &c}) {
      TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(),
                  "lstm cell: float32 CPU tensors only");
    }
    at::Tensor g = gates.contiguous(), cs = c.contiguous();
    at::Tensor h_out = at::empty({rows, hidden}, cs.options()), c_out = at::empty_like(h_out),
               tanh_c = at::empty_like(h_out), act = at::empty_like(g);
    auto kernel = reinterpret_cast<CellForward>(forward_fn);
    int status = 0;
    at::parallel_for(0, rows, grain_rows(hidden), [&](int64_t begin, int64_t end) {
      if (kernel(g.data_ptr<float>(), cs.data_ptr<float>(), h_out.data_ptr<float>(),
                 c_out.data_ptr<float>(), act.data_ptr<float>(), tanh_c.data_ptr<float>(), hidden,
                 begin, end) != 0) {
        status = 1;
      }
    });
    TORCH_CHECK(status == 0, "lstm cell: the forward kernel failed");
    ctx->saved_data["act"] = act;
    ctx->save_for_backward({cs});
    ctx->saved_data["tanh_c"] = tanh_c;
    ctx->saved_data["backward"] = backward_fn;
    return {h_out, c_out};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    at::Tensor act = ctx->saved_data["act"].toTensor(), cs = ctx->get_saved_variables()[0],
               tanh_c = ctx->saved_data["tanh_c"].toTensor();
    const int64_t rows = cs.size(0), hidden = cs.size(1);
    // an output nothing downstream read has no gradient: the kernel reads it as zero
    at::Tensor dh = grads[0].defined() ? grads[0].to(at::kFloat).contiguous() : at::Tensor();
    at::Tensor dc = grads[1].defined() ? grads[1].to(at::kFloat).contiguous() : at::Tensor();
    at::Tensor d_gates = at::empty_like(act), d_c = at::empty_like(cs);
    auto kernel = reinterpret_cast<CellBackward>(ctx->saved_data["backward"].toInt());
    const float* dh_ptr = dh.defined() ? dh.data_ptr<float>() : nullptr;
    const float* dc_ptr = dc.defined() ? dc.data_ptr<float>() : nullptr;
    int status = 0;
    at::parallel_for(0, rows, grain_rows(hidden), [&](int64_t begin, int64_t end) {
      if (kernel(act.data_ptr<float>(), cs.data_ptr<float>(), tanh_c.data_ptr<float>(), dh_ptr,
                 dc_ptr, d_gates.data_ptr<float>(), d_c.data_ptr<float>(), hidden, begin,
                 end) != 0) {
        status = 1;
      }
    });
    TORCH_CHECK(status == 0, "lstm cell: the backward kernel failed");
    return {d_gates, d_c, at::Tensor(), at::Tensor()};
  }
};

void write_error(const char* what, char* err, size_t err_len) {
  if (err_len == 0) return;
  std::strncpy(err, what, err_len - 1);
  err[err_len - 1] = '\0';
}

}  // namespace

// (h', c') of one LSTM step from its gates and cell state, with a backward; 0 and *h_out,
// *c_out set, or 1 and the message in err.
extern "C" int rulstm_lstm_cell(const at::Tensor* gates, const at::Tensor* c, int64_t forward_fn,
                                int64_t backward_fn, at::Tensor** h_out, at::Tensor** c_out,
                                char* err, size_t err_len) {
  try {
    variable_list out = LstmCell::apply(*gates, *c, forward_fn, backward_fn);
    *h_out = new at::Tensor(out[0]);
    *c_out = new at::Tensor(out[1]);
    return 0;
  } catch (const std::exception& e) {
    write_error(e.what(), err, err_len);
    return 1;
  }
}
