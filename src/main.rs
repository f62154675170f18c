//! The `codemerge` binary: parse the config, then serve (open the data directory, serve, shut
//! down on SIGTERM or Ctrl-C), move a data directory's chunks into a bucket, or run a client
//! subcommand (`codemerge::cli`).

use std::time::Duration;

use anyhow::{bail, Context};
use clap::Parser;
use codemerge::codebook::Limits;
use codemerge::config::{Cli, Command, MoveArgs, ServeArgs};
use codemerge::http::{auth::Auth, HttpLimits};

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Serve(args) => {
            init_tracing();
            serve(args).await
        }
        Command::Move(args) => {
            init_tracing();
            move_data(args).await
        }
        Command::Client(cmd) => std::process::exit(codemerge::cli::run(cmd).await),
    }
}

/// `codemerge move`: the chunks first (the index then records the bucket), then the index.
async fn move_data(args: MoveArgs) -> anyhow::Result<()> {
    let dir = args.data_dir.clone();
    let (chunks, metadata) = (args.chunks.clone(), args.metadata.clone());
    let said = tokio::task::spawn_blocking(move || -> anyhow::Result<Vec<String>> {
        let index = codemerge::store::open_index(&dir)
            .with_context(|| format!("opening the index of {}", dir.display()))?;
        let mut said = Vec::new();
        if let Some(bucket) = &chunks {
            let moved = codemerge::codebook::move_chunks(&index, &dir, bucket)
                .with_context(|| format!("moving the chunks of {}", dir.display()))?;
            said.push(format!(
                "moved {} chunks ({} bytes) to {}, each read back and compared byte for byte. The files under {} are no longer read: remove them once satisfied.",
                moved.chunks,
                moved.bytes,
                bucket.url(),
                dir.join("chunks").display()
            ));
        }
        if let Some(url) = &metadata {
            let moved = codemerge::pg::move_in(&index, url)
                .with_context(|| format!("moving the index of {}", dir.display()))?;
            said.push(format!(
                "moved {} codebooks ({} entries) to the database, read back and compared. The index under {} is no longer read.",
                moved.codebooks,
                moved.entries,
                dir.join("index").display()
            ));
        }
        Ok(said)
    })
    .await??;
    for line in said {
        println!("{line}");
    }
    let mut flags = Vec::new();
    if let Some(url) = &args.metadata {
        flags.push(format!("--metadata {url}"));
    }
    if let Some(b) = &args.chunks {
        flags.push(format!("--chunks {}", b.url()));
    }
    println!("Serve it with {} from now on.", flags.join(" "));
    Ok(())
}

fn init_tracing() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("CODEMERGE_LOG")
                .unwrap_or_else(|_| "info".into()),
        )
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(std::io::stderr)
        .init();
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let auth = match &args.tokens {
        Some(path) => Auth::from_file(path).map_err(anyhow::Error::msg)?,
        None => Auth::default(),
    };
    if !args.listen.ip().is_loopback() && !auth.enabled() && !args.insecure {
        bail!(
            "refusing to listen on {} without tokens: give --tokens FILE (or CODEMERGE_TOKENS_FILE), or --insecure to allow it anyway",
            args.listen
        );
    }
    let limits = Limits {
        max_header_bytes: args.max_header_bytes,
        max_tensors: args.max_tensors,
        max_projection_bytes: args.max_projection_bytes,
        merge_cache_bytes: args.merge_cache_bytes,
        memory_budget_bytes: args.memory_budget_bytes,
        min_free_bytes: args.min_free_bytes,
        verify_window_s: args.verify_window_seconds,
        trim_memory_bytes: args.trim_memory_bytes,
        compress: args.compress == "zstd",
        ..Limits::default()
    };
    let http_limits = HttpLimits {
        max_upload_bytes: args.max_upload_bytes,
        max_json_bytes: args.max_json_bytes,
        stall_timeout_s: args.stall_timeout_s,
        max_concurrent_uploads: args.max_concurrent_uploads as usize,
    };
    let storage = codemerge::store::Storage {
        data_dir: args.data_dir.clone(),
        metadata: args.metadata.clone(),
        chunks: args.chunks.clone(),
        chunk_cache_bytes: args.chunk_cache_bytes,
        chunk_grace_s: args.chunk_grace_s,
    };
    let (app, _svc) = tokio::task::spawn_blocking(move || {
        codemerge::open_app(&storage, limits, http_limits, auth)
    })
    .await?
    .with_context(|| format!("opening the data directory {}", args.data_dir.display()))?;
    let listener = tokio::net::TcpListener::bind(args.listen)
        .await
        .with_context(|| format!("binding {}", args.listen))?;
    let chunks = args.chunks.as_ref().map_or("files".into(), |b| b.url());
    tracing::info!(listen = %listener.local_addr()?, data_dir = %args.data_dir.display(), %chunks, tokens = args.tokens.is_some(), "codemerge is serving");

    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let server = axum::serve(listener, app).with_graceful_shutdown(async move {
        shutdown_signal().await;
        tracing::info!("shutting down: finishing open requests");
        let _ = stop_tx.send(true);
    });
    let timeout = Duration::from_secs(args.shutdown_timeout_s);
    let mut stop_rx2 = stop_rx.clone();
    tokio::select! {
        r = std::future::IntoFuture::into_future(server) => r?,
        _ = async move {
            let _ = stop_rx2.wait_for(|s| *s).await;
            tokio::time::sleep(timeout).await;
        } => tracing::warn!(timeout_s = args.shutdown_timeout_s, "open requests did not finish in time; ending them"),
    }
    drop(stop_rx);
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
