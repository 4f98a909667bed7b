//! Times every convolution of the Ball Transporter (nf 16, 64x64) alone: forward, weight
//! gradient and input gradient, at a given batch. `cargo run --release -p vcdn-kernels
//! --example layers -- [BATCH] [REPEATS]`.

use candle_core::{Device, Tensor, Var};
use std::time::Instant;
use vcdn_kernels::{conv2d, conv_transpose2d};

fn median(mut f: impl FnMut(), repeats: usize) -> f64 {
    f();
    let mut t: Vec<f64> = (0..repeats)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() -> candle_core::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    let batch = args.first().copied().unwrap_or(16);
    let repeats = args.get(1).copied().unwrap_or(5);
    let dev = Device::Cpu;
    // (name, cin, cout, k, stride, side, transposed)
    let layers = [
        ("enc1 k7 3->16", 3, 16, 7, 1, 64, false),
        ("enc2 k5 16->16", 16, 16, 5, 1, 64, false),
        ("enc3 k4s2 16->32", 16, 32, 4, 2, 64, false),
        ("enc4 k3 32->32", 32, 32, 3, 1, 32, false),
        ("enc5 k4s2 32->64", 32, 64, 4, 2, 32, false),
        ("ref1 T k4s2 64->64", 64, 64, 4, 2, 16, true),
        ("ref2 k3 64->32", 64, 32, 3, 1, 32, false),
        ("ref3 T k4s2 32->32", 32, 32, 4, 2, 32, true),
        ("ref4 k5 32->16", 32, 16, 5, 1, 64, false),
        ("ref5 k7 16->3", 16, 3, 7, 1, 64, false),
    ];
    println!("isa {:?}, batch {batch}", vcdn_kernels::isa());
    println!("| layer | fwd ms | fwd GF/s | wgrad ms | dgrad ms |");
    let (mut tf, mut tw, mut td) = (0.0, 0.0, 0.0);
    for (name, cin, cout, k, s, side, transposed) in layers {
        // The Transporter's k4 stride-2 layers (and their transposes) pad 1; the others keep
        // the size.
        let p = if transposed || s == 2 { 1 } else { (k - 1) / 2 };
        let x = Tensor::randn(0f32, 1.0, (batch, cin, side, side), &dev)?;
        let wshape = if transposed {
            (cin, cout, k, k)
        } else {
            (cout, cin, k, k)
        };
        let w = Var::from_tensor(&Tensor::randn(0f32, 0.1, wshape, &dev)?)?;
        let b = Var::from_tensor(&Tensor::zeros(cout, candle_core::DType::F32, &dev)?)?;
        let xv = Var::from_tensor(&x)?;
        let run = |x: &Tensor| {
            if transposed {
                conv_transpose2d(x, &w, Some(&b), s, p)
            } else {
                conv2d(x, &w, Some(&b), s, p)
            }
        };
        let y = run(&x)?;
        let r = Tensor::randn(0f32, 1.0, y.dims(), &dev)?;
        let out_side = y.dim(2)?;
        let flops = 2.0
            * (batch * cin * cout * k * k) as f64
            * if transposed {
                (side * side) as f64
            } else {
                (out_side * out_side) as f64
            };
        let f = median(
            || {
                run(&x).unwrap();
            },
            repeats,
        );
        let wg = median(
            || {
                (run(&x).unwrap() * &r)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
            },
            repeats,
        ) - f;
        let all = median(
            || {
                (run(xv.as_tensor()).unwrap() * &r)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
            },
            repeats,
        ) - f;
        let dg = all - wg;
        tf += f;
        tw += wg;
        td += dg;
        println!(
            "| {name} | {f:.2} | {:.0} | {wg:.2} | {dg:.2} |",
            flops / f / 1e6
        );
    }
    println!("| total | {tf:.2} | | {tw:.2} | {td:.2} |");
    Ok(())
}
