//! A scenario evaluator built the way a user builds one: [`EvaluatorWorker`] serving the tests'
//! [`jm2d_tests::TestPotential`], built per request from its scenario context.
use jm2d_client::EvaluatorWorker;
use jm2d_tests::test_factory;

fn main() -> anyhow::Result<()> {
    EvaluatorWorker::new(test_factory).run_from_env()?;
    Ok(())
}
