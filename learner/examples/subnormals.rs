//! Counts the subnormal floats in checkpoint files, tensor by tensor (the figures of
//! `docs/measurements.md`, 2026-12-17):
//! `cargo run --release --example subnormals -p learner -- runs/<run>/checkpoint/tensors.safetensors`
//! Counted on the bits, so the process's floating-point setting does not matter.

fn main() -> anyhow::Result<()> {
    let files: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(!files.is_empty(), "usage: subnormals <file.safetensors>...");
    for f in files {
        let mut named = tch::Tensor::read_safetensors(&f).map_err(|e| anyhow::anyhow!("{f}: {e}"))?;
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let (mut all, mut sub) = (0usize, 0usize);
        println!("{f}");
        println!("{:40} {:>10} {:>10} {:>10}", "tensor", "elements", "subnormal", "zero");
        for (name, t) in named {
            let bits: Vec<u32> = match t.kind() {
                tch::Kind::Float => Vec::<f32>::try_from(t.flatten(0, -1))?.into_iter().map(f32::to_bits).collect(),
                // A bf16 value is the top half of an f32's bits.
                tch::Kind::BFloat16 => {
                    let raw = t.flatten(0, -1).view_dtype(tch::Kind::Int16);
                    Vec::<i16>::try_from(raw)?.into_iter().map(|b| (b as u16 as u32) << 16).collect()
                }
                _ => continue,
            };
            let subnormal = bits.iter().filter(|&&b| b & 0x7f80_0000 == 0 && b & 0x007f_ffff != 0).count();
            let zero = bits.iter().filter(|&&b| b & 0x7fff_ffff == 0).count();
            println!("{name:40} {:>10} {subnormal:>10} {zero:>10}", bits.len());
            all += bits.len();
            sub += subnormal;
        }
        println!("{:40} {all:>10} {sub:>10}", "total");
    }
    Ok(())
}
