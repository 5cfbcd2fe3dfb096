//! rulstm's build script: the fused LSTM cell's autograd glue (csrc/lstm_cell.cpp).
include!("../scripts/torch_glue.rs");

fn main() {
    compile_torch_glue("csrc/lstm_cell.cpp", "rulstm_lstm_cell");
}
