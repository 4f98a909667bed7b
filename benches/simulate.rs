//! `cargo bench --bench simulate`: frames per second of simulate + render + write, 5 balls,
//! at 64x64 and 110x110, on one core and on all cores.

fn main() -> anyhow::Result<()> {
    let results = vcdn::bench::simulate_bench(16, 500, &[64, 110])?;
    vcdn::bench::print_simulate(&results);
    Ok(())
}
