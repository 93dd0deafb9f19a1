//! `a2r-server`: the adapt2reward gRPC server binary. Parses the flags, sets up logging, binds
//! the port and runs [`a2r_server::run`] until SIGTERM/SIGINT; a model that cannot be loaded
//! stops it with exit status 1 and a message naming the file and the key. Before anything
//! else it sets how oneDNN's OpenMP threads wait (`adapt2reward::model::onednn::openmp`).
use std::path::Path;

use a2r_server::{LogFormat, ServeError, ServerArgs};
use clap::Parser;

fn init_tracing(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "info,h2=warn,hyper=warn,tower=warn".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().flatten_event(true).init(),
    }
}

fn write_bound_addr(path: &Path, addr: &std::net::SocketAddr) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, addr.to_string())?;
    std::fs::rename(&tmp, path)
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = ctrl_c => {},
                    _ = term.recv() => {},
                }
            }
            Err(_) => {
                let _ = ctrl_c.await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

fn main() -> anyhow::Result<()> {
    // Before any thread starts: how oneDNN's OpenMP threads wait (a short spin unless the user
    // set OMP_WAIT_POLICY or GOMP_SPINCOUNT; adapt2reward::model::onednn::openmp).
    let spin = adapt2reward::model::onednn::openmp::default_spin();
    let args = ServerArgs::parse();
    init_tracing(args.log_format);
    if let Some((k, v)) = spin {
        tracing::debug!("{k}={v} (OpenMP threads spin briefly, then sleep)");
    }
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?
        .block_on(serve(args))
}

async fn serve(args: ServerArgs) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(args.addr).await?;
    if let Some(p) = &args.bound_addr_file {
        write_bound_addr(p, &listener.local_addr()?)?;
    }
    match a2r_server::run(listener, shutdown_signal(), args).await {
        Ok(()) => Ok(()),
        Err(ServeError::StartUp(e)) => {
            eprintln!("a2r-server: start-up failed: {e}");
            std::process::exit(1);
        }
        Err(e) => Err(e.into()),
    }
}
