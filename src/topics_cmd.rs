//! `diver topics`: the bus topic table, or one topic's tensors (`--schema TOPIC`, generated
//! from `diver_bus::schema`).

use diver_bus::{schema, topics};

#[derive(clap::Args)]
pub struct TopicsArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Include benchmark and test topics.
    #[arg(long)]
    all: bool,
    /// Print the tensors (name, dtype, shape in the configured sizes) and slots of one topic.
    #[arg(long, value_name = "TOPIC")]
    schema: Option<String>,
}

fn print_schema(name: &str, json: bool) -> anyhow::Result<()> {
    let topic = topics::by_name(name)?;
    let doc = schema::describe(topic);
    if json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    let Some(s) = schema::of(topic) else {
        println!("{name}: free-form tensors (no schema)");
        return Ok(());
    };
    println!(
        "{name} (schema id {}): {}",
        topic.schema_id, topic.description
    );
    println!("{:<12} {:<5} {:<18}  doc", "tensor", "dtype", "shape");
    for t in s.tensors {
        println!(
            "{:<12} {:<5} {:<18}  {}",
            t.name,
            t.dtype.safetensors(),
            t.shape_text(),
            t.doc
        );
    }
    if let Some(sl) = s.slots {
        println!("slots of {}:", sl.tensor);
        for (i, (n, doc)) in sl.names.iter().enumerate() {
            println!("  [{i}] {n:<16} {doc}");
        }
    }
    Ok(())
}

pub fn run(args: TopicsArgs) -> anyhow::Result<()> {
    if let Some(name) = &args.schema {
        return print_schema(name, args.json);
    }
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
