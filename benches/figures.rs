//! `cargo bench`: prints the same performance figures as `qloop bench`.

fn main() -> anyhow::Result<()> {
    let figures = qloop::bench::figures(1.0, &[])?;
    qloop::bench::print_table(&figures);
    Ok(())
}
