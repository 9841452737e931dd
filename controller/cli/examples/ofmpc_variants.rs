//! The OF-MPC design variants of `madrpc reproduce` alone (docs/method.md §6), as a table:
//! `cargo run --release -p madrpc-cli --example ofmpc_variants`.

use madrpc_cli::reproduce::variants;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("| scenario | variant | t98 | OS % | TV servo | MD % | ITAE | TV reg. | fallbacks | warm |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in variants::run_all()? {
        match &r.metrics {
            Ok(m) => {
                let (t98, os, tvs, md, itae, tvr) = variants::summary(m);
                println!(
                    "| {} | {} | {} | {os:.2} | {tvs:.2} | {md:.1} | {itae:.3} | {tvr:.2} | {} | {} |",
                    r.scenario,
                    r.variant.name,
                    t98.map_or("never".into(), |v| format!("{v:.1}")),
                    m.audit.slack_fallbacks,
                    m.audit.warm_point_uses
                );
            }
            Err(e) => println!("| {} | {} | refused: {e} |", r.scenario, r.variant.name),
        }
    }
    Ok(())
}
