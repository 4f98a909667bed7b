//! `cargo bench --bench cloth`: the Fabric world's physics and rendering frames per second,
//! one core, particles and constraints counted.

fn main() -> anyhow::Result<()> {
    let results = vcdn::bench::cloth_bench(6, 300)?;
    vcdn::bench::print_cloth(&results);
    Ok(())
}
