//! A small tokio runtime of a storage client's own (the object store's, PostgreSQL's), so the
//! synchronous domain can wait for async requests from any thread: a plain one, tokio's
//! blocking pool, even an async one (which the server's own runtime would forbid).

use std::future::Future;

pub struct Runtime(Option<tokio::runtime::Runtime>);

impl Runtime {
    /// A runtime of `threads` workers named `name`.
    pub fn new(name: &str, threads: usize) -> std::io::Result<Runtime> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(threads)
            .thread_name(name)
            .enable_all()
            .build()?;
        Ok(Runtime(Some(rt)))
    }

    fn rt(&self) -> &tokio::runtime::Runtime {
        self.0.as_ref().expect("the runtime lives until drop")
    }

    /// Runs `fut` on the runtime and waits for it.
    pub fn run<T: Send + 'static>(&self, fut: impl Future<Output = T> + Send + 'static) -> T {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        self.rt().spawn(async move {
            let _ = tx.send(fut.await);
        });
        rx.recv().expect("the runtime runs its tasks")
    }

    /// Starts `fut` on the runtime without waiting for it.
    pub fn spawn<F>(&self, fut: F)
    where
        F: Future + Send + 'static,
        F::Output: Send + 'static,
    {
        self.rt().spawn(fut);
    }
}

impl Drop for Runtime {
    fn drop(&mut self) {
        // Dropping a runtime may block, which an async context forbids; this does not.
        if let Some(rt) = self.0.take() {
            rt.shutdown_background();
        }
    }
}
