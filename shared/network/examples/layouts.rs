//! Measures faer f32 matmul GFLOP/s for the row-major layouts the trainer uses (hidden 256, batch 256).
//! `cargo run --release -p jm2d-network --example layouts`
use std::time::Instant;

use faer::{Accum, MatMut, MatRef, Par};

fn time(name: &str, flops: f64, mut f: impl FnMut()) {
    f();
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..50 {
            f();
        }
        best = best.min(t.elapsed().as_secs_f64() / 50.0);
    }
    println!("{name:<48} {:>7.1} GFLOP/s", flops / best / 1e9);
}

fn rm(d: &[f32], r: usize, c: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice(d, r, c)
}
fn cm(d: &[f32], r: usize, c: usize) -> MatRef<'_, f32> {
    MatRef::from_column_major_slice(d, r, c)
}

fn main() {
    let (b, h) = (256usize, 256usize);
    let x = vec![0.5f32; b * h];
    let w = vec![0.25f32; h * h];
    let mut y = vec![0.0f32; b * h];
    let fl = 2.0 * (b * h * h) as f64;
    for (name, acc) in [("replace", Accum::Replace), ("add", Accum::Add)] {
        time(&format!("Y(rm) = X(rm)·Wᵀ(rm) {name}"), fl, || {
            faer::linalg::matmul::matmul(
                MatMut::from_row_major_slice_mut(&mut y, b, h),
                acc,
                rm(&x, b, h),
                rm(&w, h, h).transpose(),
                1.0,
                Par::Seq,
            )
        });
        time(&format!("Y(rm) = X(rm)·W(rm) {name}"), fl, || {
            faer::linalg::matmul::matmul(
                MatMut::from_row_major_slice_mut(&mut y, b, h),
                acc,
                rm(&x, b, h),
                rm(&w, h, h),
                1.0,
                Par::Seq,
            )
        });
        time(&format!("dW(rm) = dYᵀ(rm)·X(rm) {name}"), fl, || {
            faer::linalg::matmul::matmul(
                MatMut::from_row_major_slice_mut(&mut y, h, h),
                acc,
                rm(&x, b, h).transpose(),
                rm(&x, b, h),
                1.0,
                Par::Seq,
            )
        });
        time(&format!("Y(cm) = X(cm)·W(cm) {name}"), fl, || {
            faer::linalg::matmul::matmul(
                MatMut::from_column_major_slice_mut(&mut y, b, h),
                acc,
                cm(&x, b, h),
                cm(&w, h, h),
                1.0,
                Par::Seq,
            )
        });
    }
}
