//! `himha stand | walk | dock | sit | damp | clear`: one request to the running service.

use anyhow::Result;

use himha::ipc::service as ipcsvc;
use himha::ipc::types::CommandMsg;

/// Sends one request; prints what happened or why not. Exit 0 accepted, 2 refused, 1 no service.
pub fn request(instance: &str, k: u32, args: [f32; 4]) -> Result<i32> {
    let reply = ipcsvc::request_once(
        instance,
        CommandMsg {
            kind: k,
            source: 0,
            args,
        },
    )?;
    println!("{}", reply.text());
    Ok(if reply.accepted != 0 { 0 } else { 2 })
}
