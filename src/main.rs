/// Large buffers on huge pages: the matrix kernels stall on page walks without them.
#[global_allocator]
static ALLOC: mopo_rex::nn::huge_pages::HugePages = mopo_rex::nn::huge_pages::HugePages;

fn main() -> std::process::ExitCode {
    mopo_rex::cli::main()
}
