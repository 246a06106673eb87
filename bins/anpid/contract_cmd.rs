//! `anpid contract`: the controller contract of this build (docs/controller-contract.md), from
//! the code itself, so that a binding can check itself against the binary it talks to.

use std::process::ExitCode;

use anpid::ipc::contract;

#[derive(Debug, clap::Args)]
pub struct ContractArgs {
    /// Print the contract as one JSON object (type names, sizes, alignments, field offsets,
    /// layout hashes).
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &ContractArgs) -> anyhow::Result<ExitCode> {
    let contract = contract::contract();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&contract)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "anpid controller contract v{} (iceoryx2 {}), services under {}",
        contract.contract_version, contract.iceoryx2_version, contract.service_prefix
    );
    for service in &contract.services {
        println!(
            "  {:<9} {:<17} {:<24} controller: {}",
            service.leaf, service.pattern, service.payload, service.controller_role
        );
    }
    for message in &contract.messages {
        println!(
            "\n{} ({}): size {}, align {}, layout hash {}",
            message.type_name, message.rust_name, message.size, message.align, message.hash
        );
        for field in &message.fields {
            println!(
                "  {:>4} {:>4}  {:<20} {:<16} {}",
                field.offset, field.size, field.name, field.ty, field.unit
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
