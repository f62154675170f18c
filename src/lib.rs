pub mod math;
pub mod safetensors;
