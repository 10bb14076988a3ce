//! `diver topics`: the bus topic table.

use diver_bus::topics;

#[derive(clap::Args)]
pub struct TopicsArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Include benchmark and test topics.
    #[arg(long)]
    all: bool,
}

pub fn run(args: TopicsArgs) -> anyhow::Result<()> {
    let rows: Vec<_> = topics::ALL
        .iter()
        .filter(|t| args.all || t.schema_id < 100)
        .collect();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!(
        "{:<10} {:>6} {:<11} {:>11} {:>7} {:>6}  description",
        "topic", "schema", "qos", "max_payload", "history", "buffer"
    );
    for t in rows {
        println!(
            "{:<10} {:>6} {:<11} {:>11} {:>7} {:>6}  {}",
            t.name,
            t.schema_id,
            format!("{:?}", t.qos),
            t.max_payload,
            t.history,
            t.buffer,
            t.description
        );
    }
    Ok(())
}
